import math

import pytest
import torch

from cac.sim.references import (
    TURTLEBOT_PATTERNS,
    pattern_references,
    rollout_references,
    sample_references,
)
from cac.sim.step_rule import clip_control, euler_step
from cac.systems import make_system


def _bank(system, count=64, seed=0):
    return sample_references(system, count, torch.Generator().manual_seed(seed))


def test_shapes_and_lengths(system):
    bank = _bank(system)
    L = system.spec.steps
    assert bank.x.shape == (64, L + 1, system.n)
    assert bank.u.shape == (64, L, system.m)
    assert bool(((bank.length >= 1) & (bank.length <= L)).all())


def test_controls_respect_the_reference_clip(system):
    bank = _bank(system)
    lo, hi = 0.75 * system.u_min, 0.75 * system.u_max
    assert bool((bank.u >= lo - 1e-6).all()) and bool((bank.u <= hi + 1e-6).all())


def test_initial_reference_states_lie_in_X0(system):
    bank = _bank(system)
    x0 = bank.x[:, 0]
    assert bool((x0 >= system.x0_min - 1e-6).all()) and bool((x0 <= system.x0_max + 1e-6).all())


def test_shared_columns_give_identical_controls():
    pvtol = _bank(make_system("pvtol"))
    torch.testing.assert_close(pvtol.u[..., 0], pvtol.u[..., 1], rtol=0, atol=0)
    quad = _bank(make_system("quadrotor"))
    for j in range(1, 4):
        torch.testing.assert_close(quad.u[..., 0], quad.u[..., j], rtol=0, atol=0)
    car = _bank(make_system("car"))
    assert bool((car.u[..., 1] == 0).all())  # a* ≡ 0
    assert car.u[..., 0].abs().max() > 0.1
    lander = _bank(make_system("neurallander"))
    assert not torch.allclose(lander.u[..., 0], lander.u[..., 1])


def test_sinusoid_structure_of_car_controls():
    """Unclipped car turn rates are a unit-norm combination of sin(2π i t / T), i = 1..10."""
    car = make_system("car")
    bank = _bank(car, 16)
    t = torch.arange(200, dtype=torch.float64) * 0.03
    basis = torch.stack([torch.sin(2 * math.pi * i * t / 6.0) for i in range(1, 11)], -1)
    for r in range(16):
        omega = bank.u[r, :, 0].double()
        if omega.abs().max() >= 2.25 - 1e-6:
            continue  # clipped somewhere: the least-squares identity no longer holds
        w = torch.linalg.lstsq(basis, omega.unsqueeze(-1)).solution.squeeze(-1)
        torch.testing.assert_close(basis @ w, omega, atol=1e-5, rtol=0)
        assert w.norm().item() == pytest.approx(1.0, abs=1e-4)


def test_states_follow_the_step_rule_until_termination(system):
    bank = _bank(system, 16)
    for r in range(16):
        L = int(bank.length[r])
        x_next, term = euler_step(system, bank.x[r, :L], clip_control(system, bank.u[r, :L]))
        torch.testing.assert_close(x_next, bank.x[r, 1 : L + 1])
        assert not bool(term.any())
        if L < system.spec.steps:  # the step from x*_L leaves the box: the reference stops
            _, term = euler_step(system, bank.x[r, L : L + 1], bank.u[r, L : L + 1])
            assert bool(term.all())
            torch.testing.assert_close(bank.x[r, L:], bank.x[r, L].expand_as(bank.x[r, L:]))


def test_same_seed_same_references_different_seed_different(system):
    a, b, c = _bank(system, 8, 5), _bank(system, 8, 5), _bank(system, 8, 6)
    assert torch.equal(a.x, b.x) and torch.equal(a.u, b.u) and torch.equal(a.length, b.length)
    spec = system.spec
    # A regulation task (X₀ one point, no sinusoid: Segway, CartPole) has a single reference.
    if spec.x0_bounds[0] == spec.x0_bounds[1] and not any(spec.ref_scale):
        assert torch.equal(a.x, c.x) and torch.equal(a.u, c.u)
    else:
        assert not torch.equal(a.u, c.u)


def test_rollout_stops_at_first_termination():
    car = make_system("car")
    x0 = torch.tensor([[4.9, 0.0, 0.0, 1.5]])  # heading +x at 1.5 m/s: leaves x ≤ 5 on step 3
    u = torch.zeros(1, 10, 2)
    bank = rollout_references(car, x0, u)
    assert int(bank.length[0]) == 2
    torch.testing.assert_close(bank.x[0, 2], torch.tensor([4.99, 0.0, 0.0, 1.5]))


@pytest.mark.parametrize("pattern", TURTLEBOT_PATTERNS)
def test_turtlebot_patterns(pattern):
    tb = make_system("turtlebot")
    bank = pattern_references(tb, pattern, 3, torch.Generator().manual_seed(0))
    t = torch.arange(200) * 0.1
    v, omega = bank.u[0, :, 0], bank.u[0, :, 1]
    if pattern == "sine":
        torch.testing.assert_close(omega, 0.4 * torch.sin(0.5 * t))
        assert bool((v == 0.15).all())
    if pattern == "straight":
        assert bool((omega == 0).all())
    assert bool((bank.x[:, :, 2] >= 0).all()) and bool((bank.x[:, :, 2] <= 2 * math.pi).all())


def test_patterns_are_turtlebot_only():
    with pytest.raises(ValueError, match="turtlebot only"):
        pattern_references(make_system("car"), "sine", 1, torch.Generator())
    with pytest.raises(ValueError, match="unknown pattern"):
        pattern_references(make_system("turtlebot"), "zigzag", 1, torch.Generator())
