import math

import numpy as np
import pytest
import torch

from cac.control.lqr import LQRConfig, LQRController, gain_schedule, linearise
from cac.control.riccati import RiccatiError, lqr_gain, lqr_gains
from cac.eval.banks import make_bank
from cac.eval.controllers import OpenLoop
from cac.eval.harness import rollout
from cac.sim.tracking import Observation
from cac.systems import make_system
from tests.linear import Linear


class DoubleIntegrator(Linear):
    A = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=torch.float64)


@pytest.mark.parametrize(("q", "r"), [(1.0, 1.0), (4.0, 0.25), (0.5, 2.0)])
def test_scalar_integrator_matches_the_closed_form(q, r):
    K, P = lqr_gain(np.zeros((1, 1)), np.ones((1, 1)), q * np.eye(1), r * np.eye(1))
    assert P[0, 0] == pytest.approx(math.sqrt(q * r))
    assert K[0, 0] == pytest.approx(math.sqrt(q / r))


@pytest.mark.parametrize(("q", "r"), [(1.0, 1.0), (4.0, 0.25), (0.5, 2.0)])
def test_batched_solve_matches_the_scalar_closed_form(q, r):
    K, P, ok = lqr_gains(
        torch.zeros(1, 1, 1), torch.ones(1, 1, 1), q * torch.eye(1), r * torch.eye(1)
    )
    assert bool(ok.all())
    assert float(P) == pytest.approx(math.sqrt(q * r), rel=1e-12)
    assert float(K) == pytest.approx(math.sqrt(q / r), rel=1e-12)


def test_batched_solve_matches_scipy_on_random_pairs():
    generator = torch.Generator().manual_seed(0)
    n, m = 6, 2
    A = torch.randn(64, n, n, generator=generator, dtype=torch.float64)
    B = torch.randn(64, n, m, generator=generator, dtype=torch.float64)
    Q, R = 2.0 * torch.eye(n, dtype=torch.float64), 0.5 * torch.eye(m, dtype=torch.float64)
    K, P, ok = lqr_gains(A, B, Q, R)
    assert bool(ok.all())
    for i in range(A.shape[0]):
        K_ref, P_ref = lqr_gain(A[i].numpy(), B[i].numpy(), Q.numpy(), R.numpy())
        np.testing.assert_allclose(P[i].numpy(), P_ref, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(K[i].numpy(), K_ref, rtol=1e-9, atol=1e-10)


def test_batched_solve_rejects_only_the_unstabilisable_pairs():
    # B drives x₁ only; ẋ₂ = 0 (marginal) and ẋ₂ = x₂ cannot be stabilised, ẋ₂ = −x₂ can.
    A = torch.stack((torch.zeros(2, 2), torch.eye(2), -torch.eye(2)))
    B = torch.tensor([[1.0], [0.0]]).expand(3, 2, 1)
    _, _, ok = lqr_gains(A, B, torch.eye(2), torch.eye(1))
    assert ok.tolist() == [False, False, True]
    controller = LQRController(Linear())
    K, failed = controller.gains.solve(A, B)
    assert failed.tolist() == [True, True, False] and controller.fallbacks == 2
    assert bool((K[:2] == 0).all())
    K_ref, _ = lqr_gain(-np.eye(2), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
    np.testing.assert_allclose(K[2].numpy(), K_ref, rtol=1e-9)


def test_an_undamped_unreachable_mode_is_rejected_by_both_solvers():
    # ẋ₂ = ω x₃, ẋ₃ = −ω x₂ with B acting on x₁ only: no stabilising solution exists, yet the
    # closed loop's eigenvalues come out at ±1e-16 in some coordinates.
    generator = np.random.default_rng(0)
    for _ in range(50):
        T, _ = np.linalg.qr(generator.standard_normal((3, 3)))
        w = generator.uniform(0.1, 10.0)
        A = T @ np.array([[generator.standard_normal(), 0, 0], [0, 0, w], [0, -w, 0]]) @ T.T
        B = T[:, :1]
        _, _, ok = lqr_gains(
            torch.tensor(A)[None], torch.tensor(B)[None], torch.eye(3), torch.eye(1)
        )
        assert not bool(ok[0])
        with pytest.raises(RiccatiError):
            lqr_gain(A, B, np.eye(3), np.eye(1))


def test_scipy_rescues_a_pair_the_batched_solve_rejects_and_failures_keep_previous(monkeypatch):
    import cac.control.lqr as lqr_module

    A = torch.stack((-torch.eye(2), torch.eye(2), -2 * torch.eye(2))).double()
    B = torch.tensor([[1.0], [0.0]]).double().expand(3, 2, 1)
    real = lqr_module.lqr_gains

    def rejecting_the_first(*args):
        K, P, ok = real(*args)
        ok = ok.clone()
        ok[0] = False
        return K, P, ok

    monkeypatch.setattr(lqr_module, "lqr_gains", rejecting_the_first)
    gains = LQRConfig()
    solver = lqr_module.LQRGains(gains, 2, 1)
    previous = torch.full((3, 1, 2), 7.0, dtype=torch.float64)
    K, failed = solver.solve(A, B, previous)
    # Pair 0: rejected by the batched solve, solved by scipy; pair 1 (ẋ₂ = x₂ unreachable):
    # fails both and keeps its previous gain; pair 2: the batched gain.
    K0, _ = lqr_gain(-np.eye(2), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
    K2, _ = lqr_gain(-2 * np.eye(2), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
    np.testing.assert_allclose(K[0].numpy(), K0, rtol=1e-9)
    assert bool((K[1] == 7.0).all())
    np.testing.assert_allclose(K[2].numpy(), K2, rtol=1e-9)
    assert failed.tolist() == [False, True, False] and solver.fallbacks == 1


def test_double_integrator_textbook_gain_through_the_controller():
    system = DoubleIntegrator()
    x_ref = torch.tensor([[0.3, -0.2], [1.0, 0.5]], dtype=torch.float64)
    u_ref = torch.zeros(2, 1, dtype=torch.float64)
    A, B = linearise(system, x_ref, u_ref)
    torch.testing.assert_close(B, Linear.constant_B.expand(2, 2, 1))
    torch.testing.assert_close(A, DoubleIntegrator.A.expand(2, 2, 2))
    controller = LQRController(system)
    e = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    obs = Observation(x_ref + e, x_ref, u_ref, torch.zeros(2, 1, dtype=torch.float64))
    # Q = I, R = 1: K = [1, √3], so δu = −K e.
    expected = -torch.tensor([[1.0], [math.sqrt(3)]], dtype=torch.float64)
    torch.testing.assert_close(controller(obs), expected)
    assert controller.fallbacks == 0


def test_linear_system_under_lqr_converges():
    system = Linear()
    K, _ = lqr_gain(Linear.A.numpy(), Linear.constant_B.numpy(), np.eye(2), np.eye(1))
    closed = Linear.A.numpy() - Linear.constant_B.numpy() @ K
    x = np.array([1.0, -1.0])
    for _ in range(2000):
        x = x + 0.01 * closed @ x
    assert np.linalg.norm(x) < 1e-3
    assert system.n == 2


def test_unstabilisable_pair_raises():
    with pytest.raises(RiccatiError):
        lqr_gain(np.eye(2), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))
    with pytest.raises(RiccatiError, match="not finite"):
        lqr_gain(np.full((1, 1), np.nan), np.ones((1, 1)), np.eye(1), np.eye(1))
    with pytest.raises(ValueError, match="need A"):
        lqr_gain(np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match=r"lqr\.q"):
        LQRConfig(q=0)


def test_failed_solves_fall_back_visibly():
    system = Linear()
    controller = LQRController(system)
    controller.gains.solve(
        torch.eye(2).expand(3, 2, 2), torch.tensor([[1.0], [0.0]]).expand(3, 2, 1)
    )
    assert controller.fallbacks == 3


def test_gain_schedule_equals_the_online_gains():
    car = make_system("car")
    bank = make_bank(car, "test", references=2, errors=1)
    K, failed = gain_schedule(car, bank.references)
    assert failed == 0 and K.shape == (2, bank.references.u.shape[1], 2, 4)
    k = 17
    x_ref, u_ref = bank.references.x[:, k], bank.references.u[:, k]
    controller = LQRController(car)
    e = torch.tensor([[0.1, -0.2, 0.05, 0.3], [0.0, 0.1, -0.1, 0.0]])
    obs = Observation(x_ref + e, x_ref, u_ref, torch.zeros(2, 1))
    expected = -torch.einsum("nij,nj->ni", K[:, k].float(), e)
    torch.testing.assert_close(controller(obs), expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["car", "pvtol"])
def test_feedforward_is_applied_exactly_once(name):
    """Zero initial error and δu = 0 (open loop, or LQR at e = 0) reproduce the reference."""
    system = make_system(name)
    bank = make_bank(system, "test", references=3, errors=1)
    bank = type(bank)(bank.system, bank.split, bank.references, bank.ref_index, 0 * bank.x_err)
    for controller in (OpenLoop(system.m), LQRController(system)):
        r = rollout(system, controller, bank)
        steps = int(r.steps.min())
        assert steps > 10
        torch.testing.assert_close(r.x[:, :steps], r.x_ref[:, :steps], atol=1e-5, rtol=0)
