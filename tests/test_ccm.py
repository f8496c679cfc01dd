import dataclasses
import math

import pytest
import torch

from cac.certificates.ccm import (
    ClosedLoop,
    ccm_residuals,
    closed_loop,
    feedback_C_M,
    feedback_jacobian,
    feedback_terms,
    lie_derivatives,
    sym,
)
from cac.certificates.losses import CCMLossConfig, ccm_loss, l_pd
from cac.certificates.metric import (
    MetricGenerator,
    load_metric,
    metric_inverse,
    save_metric,
)
from cac.models.dynamics import DynamicsModel, LearnedSystem
from cac.systems import make_system
from tests.conftest import random_states
from tests.linear import Linear

LAM = 0.5


def _cmg(system, seed=0, **options):
    torch.manual_seed(seed)
    return MetricGenerator.for_system(system, **options).double()


def _reference(system, x, generator):
    x_ref = x + 0.1 * torch.randn(x.shape, generator=generator, dtype=x.dtype)
    u_ref = system.u_base.to(x) + 0.1 * torch.randn(
        x.shape[0], system.m, generator=generator, dtype=x.dtype
    )
    return x_ref, u_ref


def test_constant_metric_on_a_linear_system_matches_the_closed_form():
    system = Linear()
    W0 = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    K0 = torch.tensor([[1.5, 0.7]], dtype=torch.float64)
    x = torch.tensor([[0.3, -0.2], [1.0, 2.0], [-0.4, 0.1]], dtype=torch.float64)
    x_ref = torch.zeros_like(x)
    u_ref = torch.tensor([[0.2], [-0.1], [0.0]], dtype=torch.float64)

    def policy(x_, x_ref_, u_ref_, t_):
        return -(x_ - x_ref_) @ K0.T

    loop = closed_loop(system, x, x_ref, u_ref, policy)
    torch.testing.assert_close(loop.K, -K0.expand(3, 1, 2))
    res = ccm_residuals(lambda x_: W0.expand(x_.shape[0], 2, 2), loop, x, LAM)

    A, B = Linear.A, Linear.constant_B
    M = torch.linalg.inv(W0)
    expected_C_M = sym(M @ (A - B @ K0)) + 2 * LAM * M
    torch.testing.assert_close(res.C_M, expected_C_M.expand(3, 2, 2))
    B_perp = torch.tensor([[1.0], [0.0]], dtype=torch.float64)
    expected_C_W1 = B_perp.T @ (sym(A @ W0) + 2 * LAM * W0) @ B_perp
    # B⊥ is defined up to sign; C_W1 is quadratic in it.
    torch.testing.assert_close(res.C_W1, expected_C_W1.expand(3, 1, 1))
    torch.testing.assert_close(res.C_W2, torch.zeros(3, 1, 1, 1, dtype=torch.float64))


def test_jvp_lie_derivative_matches_finite_differences(system):
    generator = torch.Generator().manual_seed(1)
    x = random_states(system, 6, generator)
    v = torch.randn(x.shape, generator=generator, dtype=x.dtype)
    cmg = _cmg(system)
    with torch.no_grad():
        W, dW = lie_derivatives(cmg.W, x, v.unsqueeze(0))
        h = 1e-6
        fd = (cmg.W(x + h * v) - cmg.W(x - h * v)) / (2 * h)
    torch.testing.assert_close(W, cmg.W(x).detach())
    torch.testing.assert_close(dW[0], fd, rtol=1e-5, atol=1e-6)


def test_M_dot_matches_finite_differences_along_the_flow():
    car = make_system("car")
    generator = torch.Generator().manual_seed(2)
    x = random_states(car, 5, generator)
    x_ref, u_ref = _reference(car, x, generator)
    cmg = _cmg(car)
    loop = closed_loop(car, x, x_ref, u_ref, lambda a, b, c, t: -0.3 * (a - b)[:, 2:])
    with torch.no_grad():
        res = ccm_residuals(cmg.W, loop, x, LAM)
        h = 1e-6
        xdot = loop.xdot
        M_dot_fd = (cmg.M(x + h * xdot) - cmg.M(x - h * xdot)) / (2 * h)
    A_cl = loop.A + loop.B @ loop.K
    M_dot = res.C_M - sym(res.M @ A_cl) - 2 * LAM * res.M
    torch.testing.assert_close(M_dot, M_dot_fd, rtol=1e-4, atol=1e-6)


def test_full_control_enters_the_flow_of_M():
    """Ṁ is taken along ẋ = f + B(u* + δu): changing u* changes C_M through Ṁ."""
    car = make_system("car")
    generator = torch.Generator().manual_seed(3)
    x = random_states(car, 4, generator)
    cmg = _cmg(car)
    base = closed_loop(car, x, x, torch.zeros(4, 2, dtype=x.dtype))
    pushed = base._replace(u=base.u + 1.0)
    with torch.no_grad():
        a, b = ccm_residuals(cmg.W, base, x, LAM), ccm_residuals(cmg.W, pushed, x, LAM)
    # For the car A does not depend on u (constant B), so only Ṁ can differ.
    assert not torch.allclose(a.C_M, b.C_M)
    torch.testing.assert_close(a.C_W1, b.C_W1)


@pytest.mark.parametrize("name", ["turtlebot", "pvtol", "car"])
def test_C_M_is_affine_in_the_control_and_its_gain(name):
    """C₀ + Σⱼ uⱼGⱼ + sym(MBK) is Eq. (3)'s C_M for any u and K, also where B depends on x."""
    system = make_system(name)
    generator = torch.Generator().manual_seed(8)
    x = random_states(system, 5, generator)
    x_ref, u_ref = _reference(system, x, generator)
    cmg = _cmg(system)
    loop = closed_loop(system, x, x_ref, u_ref).detached()
    u = torch.randn(2, 5, system.m, generator=generator, dtype=x.dtype)
    K = torch.randn(2, 5, system.m, system.n, generator=generator, dtype=x.dtype)
    with torch.no_grad():
        got = feedback_C_M(feedback_terms(cmg.W, loop, x, LAM), u, K)
        for s in range(2):
            expected = ccm_residuals(cmg.W, loop._replace(u=u[s], K=K[s]), x, LAM).C_M
            torch.testing.assert_close(got[s], expected)


def test_metric_derivative_is_not_zero_and_changes_C_W1():
    """Regression for fault §12.1: ∂W/∂x was identically zero in the authors' code."""
    pvtol = make_system("pvtol")
    generator = torch.Generator().manual_seed(4)
    x = random_states(pvtol, 8, generator)
    cmg = _cmg(pvtol)
    loop = closed_loop(pvtol, x, x, pvtol.u_base.to(x).expand(8, 2)).detached()
    with torch.no_grad():
        _, dW = lie_derivatives(cmg.W, x, loop.f.unsqueeze(0))
        assert dW.abs().max() > 1e-3
        before = ccm_residuals(cmg.W, loop, x, LAM).C_W1
        cmg.body[0].weight.mul_(1.5)
        after = ccm_residuals(cmg.W, loop, x, LAM).C_W1
    assert (before - after).abs().max() > 1e-4


def test_constant_metric_has_zero_lie_derivative():
    car = make_system("car")
    x = random_states(car, 3, torch.Generator().manual_seed(5))
    W0 = 2.0 * torch.eye(4, dtype=x.dtype)
    _, dW = lie_derivatives(lambda x_: W0.expand(x_.shape[0], 4, 4), x, torch.ones(2, 3, 4))
    assert dW.shape == (2, 3, 4, 4) and torch.count_nonzero(dW) == 0


def test_learned_B_perp_is_an_orthonormal_null_space_basis():
    pvtol = make_system("pvtol")
    torch.manual_seed(0)
    learned = LearnedSystem(pvtol.spec, DynamicsModel(6, 2, (16,)).double())
    x = random_states(pvtol, 16, torch.Generator().manual_seed(6))
    with torch.no_grad():
        B, Bp = learned.B(x), learned.B_perp(x)
    assert Bp.shape == (16, 6, 4)
    torch.testing.assert_close(Bp.transpose(-1, -2) @ B, torch.zeros(16, 4, 2, dtype=x.dtype))
    torch.testing.assert_close(
        Bp.transpose(-1, -2) @ Bp, torch.eye(4, dtype=x.dtype).expand(16, 4, 4)
    )


def test_constant_B_perp_spans_the_unactuated_coordinates():
    car = make_system("car")
    Bp = car.B_perp(torch.zeros(2, 4, dtype=torch.float64))
    projector = Bp @ Bp.transpose(-1, -2)
    expected = torch.diag(torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(projector, expected.expand(2, 4, 4))


def test_cmg_metric_is_bounded_below_and_M_inverts_it():
    car = make_system("car")
    cmg = _cmg(car)
    x = random_states(car, 32, torch.Generator().manual_seed(7))
    with torch.no_grad():
        W, M = cmg.W(x), cmg.M(x)
    assert torch.linalg.eigvalsh(W).min() >= 0.1 - 1e-9
    torch.testing.assert_close(M @ W, torch.eye(4, dtype=x.dtype).expand(32, 4, 4))
    torch.testing.assert_close(metric_inverse(W), torch.linalg.inv(W))


def test_cmg_entropy_matches_the_gaussian_closed_form():
    car = make_system("car")
    cmg = _cmg(car, init_log_std=-1.0)
    x = random_states(car, 4, torch.Generator().manual_seed(8))
    expected = 16 * (-1.0 + 0.5 * (1 + math.log(2 * math.pi)))
    torch.testing.assert_close(cmg.entropy(x), torch.full((4,), expected, dtype=x.dtype))
    deterministic = _cmg(car, stochastic=False)
    assert torch.count_nonzero(deterministic.entropy(x)) == 0
    assert deterministic.sampler(x) == deterministic.W


def test_cmg_samples_are_reproducible_and_centred():
    car = make_system("car")
    cmg = _cmg(car)
    x = random_states(car, 3, torch.Generator().manual_seed(9)).repeat(2000, 1)
    with torch.no_grad():
        a = cmg.sampler(x, torch.Generator().manual_seed(0))(x)
        b = cmg.sampler(x, torch.Generator().manual_seed(0))(x)
        W_hat_mean, log_std = cmg.distribution(x)
    torch.testing.assert_close(a, b)
    # E[ŴᵀŴ] = μᵀμ + diag(Σᵢ σᵢⱼ²): the sample mean of W approaches it.
    expected = cmg.W_from(W_hat_mean) + torch.diag_embed((log_std.exp() ** 2).sum(-2))
    err = (a.reshape(2000, 3, 4, 4).mean(0) - expected[:3]).abs().max()
    assert err < 0.02


def test_metric_checkpoint_round_trip_and_errors(tmp_path):
    car = make_system("car")
    cmg = MetricGenerator.for_system(car)
    save_metric(tmp_path / "metric.pt", cmg)
    loaded = load_metric(tmp_path / "metric.pt")
    x = random_states(car, 5, torch.Generator().manual_seed(10), dtype=torch.float32)
    torch.testing.assert_close(loaded.W(x), cmg.W(x))
    with pytest.raises(FileNotFoundError, match="no metric checkpoint"):
        load_metric(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_metric(tmp_path / "bad.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a cac metric checkpoint"):
        load_metric(tmp_path / "other.pt")


def test_l_pd_forms():
    A = torch.diag(torch.tensor([-1.0, 2.0], dtype=torch.float64)).unsqueeze(0)
    assert float(l_pd(A, "eigen")) == pytest.approx(1.0)
    assert float(l_pd(torch.eye(2, dtype=torch.float64).unsqueeze(0), "eigen")) == 0.0
    generator = torch.Generator().manual_seed(0)
    assert float(l_pd(torch.eye(3).unsqueeze(0), "random", 64, generator)) == 0.0
    # E[relu(−zᵀAz)] for A = diag(−1, 2), z ~ U(−1, 1)²: positive, and zero for A ≽ 0.
    assert float(l_pd(A, "random", 4096, generator)) > 0.05


@pytest.mark.parametrize("name", ["car", "pvtol"])
def test_loss_gradients_reach_the_cmg_through_every_term(name):
    system = make_system(name)
    generator = torch.Generator().manual_seed(11)
    x = random_states(system, 16, generator)
    x_ref, u_ref = _reference(system, x, generator)
    cmg = _cmg(system)
    loop = closed_loop(system, x, x_ref, u_ref).detached()
    # A large margin and a small upper bound make every hinge active.
    config = CCMLossConfig(margin=50.0, w_ub=0.05, pd_form="eigen")
    loss = ccm_loss(
        cmg.sampler(x, generator),
        loop,
        x,
        system.state_error(x, x_ref),
        config,
        entropy=cmg.entropy(x),
        M_reward=cmg.M(x).detach(),
    )
    params = [p for p in cmg.parameters() if p.requires_grad]
    for term, value in loss.parts.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        total = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert total > 0, f"no gradient reaches the CMG through {term}"
    loss.total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params)


def test_lie_derivative_term_carries_gradient():
    """The ∂_ẋW part of C_M is differentiated too (not silently detached)."""
    car = make_system("car")
    generator = torch.Generator().manual_seed(12)
    x = random_states(car, 8, generator)
    cmg = _cmg(car)
    loop = closed_loop(car, x, x, torch.ones(8, 2, dtype=x.dtype)).detached()
    W_fn = cmg.W
    _, dW = lie_derivatives(W_fn, x, loop.xdot.unsqueeze(0))
    grads = torch.autograd.grad(dW.square().sum(), list(cmg.parameters()), allow_unused=True)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0


def test_closed_loop_without_policy_is_open_loop():
    car = make_system("car")
    x = random_states(car, 3, torch.Generator().manual_seed(13))
    loop = closed_loop(car, x, x, torch.ones(3, 2, dtype=x.dtype))
    assert isinstance(loop, ClosedLoop)
    assert torch.count_nonzero(loop.K) == 0
    torch.testing.assert_close(loop.xdot, car.xdot(x, loop.u))
    torch.testing.assert_close(loop.df_dx[:, 0, 2], -x[:, 3] * torch.sin(x[:, 2]))


def test_max_form_is_the_largest_violation_on_hand_matrices():
    # l_pd(−C − εI) for C = diag(0.3, −2, −1) with ε = 0.05: relu(λ_max(C) + ε) = 0.35.
    C = torch.diag(torch.tensor([0.3, -2.0, -1.0], dtype=torch.float64)).unsqueeze(0)
    eps = 0.05
    penalty = l_pd(-C - eps * torch.eye(3, dtype=torch.float64), "max")
    assert float(penalty) == pytest.approx(0.35)
    negative = torch.diag(torch.tensor([-0.3, -2.0, -1.0], dtype=torch.float64)).unsqueeze(0)
    assert float(l_pd(-negative - eps * torch.eye(3, dtype=torch.float64), "max")) == 0.0
    # A rotated matrix has the same penalty: it depends on eigenvalues only.
    Q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    rotated = Q @ C @ Q.T
    assert float(l_pd(-rotated - eps * torch.eye(3, dtype=torch.float64), "max")) == (
        pytest.approx(0.35)
    )


def test_c3m_form_averages_over_violating_directions_only():
    # A = diag(−a, b), z = (cos θ, sin θ) uniform: violation a cos²θ − b sin²θ where positive.
    a, b = 1.0, 3.0
    A = torch.diag(torch.tensor([-a, b], dtype=torch.float64)).unsqueeze(0)
    theta = torch.linspace(0, 2 * math.pi, 200_001, dtype=torch.float64)[:-1]
    v = a * torch.cos(theta) ** 2 - b * torch.sin(theta) ** 2
    expected = float(v[v > 0].mean())
    generator = torch.Generator().manual_seed(3)
    estimate = float(l_pd(A, "c3m", 200_000, generator))
    assert estimate == pytest.approx(expected, rel=0.01)
    # The paper's form averages over all directions, so it reports less for the same A.
    assert float(l_pd(A, "random", 200_000, generator)) < 0.5 * estimate
    # On random SPD matrices no direction violates: every form is exactly zero.
    G = torch.randn(16, 4, 4, generator=generator, dtype=torch.float64)
    spd = G @ G.transpose(-1, -2) + 0.1 * torch.eye(4, dtype=torch.float64)
    for form in ("random", "eigen", "max", "c3m"):
        assert float(l_pd(spd, form, 64, generator).abs().max()) == 0.0


def _loss(system, **config):
    generator = torch.Generator().manual_seed(21)
    x = random_states(system, 8, generator)
    x_ref, u_ref = _reference(system, x, generator)
    loop = closed_loop(system, x, x_ref, u_ref).detached()
    cmg = _cmg(system)
    return ccm_loss(
        cmg.W,
        loop,
        x,
        system.state_error(x, x_ref),
        CCMLossConfig(pd_form="eigen", **config),
        driftless=system.spec.driftless,
    )


def test_driftless_systems_drop_the_strong_ccm_terms():
    turtlebot, car = make_system("turtlebot"), make_system("car")
    assert turtlebot.spec.driftless and not car.spec.driftless
    assert set(_loss(turtlebot).parts) == {"pd_M", "upper_bound"}
    assert set(_loss(car).parts) == {"pd_M", "pd_W1", "w2", "upper_bound"}
    # Why: with f ≡ 0, C_W1 = 2λ·B⊥ᵀWB⊥ is positive definite for every W.
    C_W1 = _loss(turtlebot).residuals.C_W1
    assert bool((torch.linalg.eigvalsh(C_W1) > 0).all())


def test_squared_w2_is_the_sum_of_squared_frobenius_norms():
    car = make_system("car")
    loss = _loss(car, w2_squared=True)
    norms = torch.linalg.matrix_norm(loss.residuals.C_W2)
    torch.testing.assert_close(loss.parts["w2"], norms.square().sum(-1).mean())


def test_certificate_statistics_of_a_linear_closed_loop():
    from cac.certificates.statistics import closed_loop_rate, condition_stats, conditions
    from cac.sim.tracking import Observation

    system = Linear()
    K0 = torch.tensor([[1.5, 0.7]], dtype=torch.float64)

    def policy(x_, x_ref_, u_ref_, t_):
        return -(x_ - x_ref_) @ K0.T.to(x_)

    x = torch.tensor([[0.3, -0.2], [1.0, 2.0]], dtype=torch.float64)
    loop = closed_loop(system, x, torch.zeros_like(x), torch.zeros(2, 1, dtype=x.dtype), policy)
    # A − BK = [[0, 1], [−2.5, −1.2]]: eigenvalues −0.6 ± i·√(2.5 − 0.36).
    torch.testing.assert_close(closed_loop_rate(loop), torch.full((2,), -0.6, dtype=x.dtype))
    cmg = _cmg(system).float()  # condition_stats works in float32, like the networks
    obs = Observation(x, torch.zeros_like(x), torch.zeros(2, 1, dtype=x.dtype), x[:, :1] * 0)
    fast = condition_stats(system, cmg, obs, policy, lam=0.5)
    slow = condition_stats(system, cmg, obs, policy, lam=0.7)
    assert fast["closed_loop_contracting_fraction"] == 1.0  # −0.6 < −0.5
    assert slow["closed_loop_contracting_fraction"] == 0.0  # −0.6 > −0.7
    assert fast["closed_loop_max_real_eig"]["median"] == pytest.approx(-0.6)
    assert fast["conditions"] == ["C_M", "C_W1", "C_W2"]
    assert conditions(make_system("turtlebot")) == ("C_M",)


def test_no_gain_moves_the_part_of_C_M_along_W_B_perp():
    car = make_system("car")
    generator = torch.Generator().manual_seed(10)
    x = random_states(car, 16, generator)
    x_ref, u_ref = _reference(car, x, generator)
    cmg = _cmg(car)
    loop = closed_loop(car, x, x_ref, u_ref).detached()
    with torch.no_grad():
        a = ccm_residuals(cmg.W, loop, x, LAM)
        b = ccm_residuals(cmg.W, loop._replace(K=torch.randn_like(loop.K)), x, LAM)
    N = a.W @ loop.B_perp
    assert not torch.allclose(a.C_M, b.C_M)
    torch.testing.assert_close(N.mT @ a.C_M @ N, N.mT @ b.C_M @ N)


@pytest.mark.parametrize(
    ("W0", "attainable"),
    # For ẋ = Ax + Bu, B⊥ = e₁ and a constant W: (WB⊥)ᵀC_M(WB⊥) = 2(AW)₁₁ + 2λW₁₁ = 2w₁₂ + w₁₁.
    [([[1.0, -1.0], [-1.0, 2.0]], True), ([[1.0, 0.2], [0.2, 1.0]], False)],
)
def test_attainable_fraction_is_where_a_high_gain_certifies(W0, attainable):
    """Finsler's lemma, constructively: where (WB⊥)ᵀC_M(WB⊥) ≺ 0 the gain K = −ρBᵀM, ρ large,
    makes C_M ≺ 0; where it is not, no gain does."""
    from cac.certificates.statistics import condition_stats
    from cac.sim.tracking import Observation

    system = Linear()
    W = torch.tensor(W0)

    class Constant:
        def W(self, x_):
            return W.to(x_).expand(x_.shape[0], 2, 2)

    x = torch.tensor([[0.3, -0.2], [1.0, 2.0], [-0.5, 0.4]])
    obs = Observation(x, torch.zeros_like(x), torch.zeros(3, 1), torch.zeros(3, 1))
    gain = -1e3 * Linear.constant_B.float().T @ torch.linalg.inv(W)

    def high(x_, x_ref_, u_ref_, t_):
        return (x_ - x_ref_) @ gain.T

    stats = condition_stats(system, Constant(), obs, high, LAM)
    assert stats["C_M_attainable_fraction"] == float(attainable)
    assert stats["C_M_negative_fraction"] == float(attainable)


def test_cmg_warm_up_finds_a_ccm_of_a_linear_closed_loop():
    """ẋ = Ax + Bu with u = −K(x − x*): A − BK is Hurwitz with rate 0.6 > λ = 0.5, so a constant
    CCM exists; gradient steps on Eq. (9), stopped as CAC's warm-up stops (the CCM terms at a
    target, here 1e-3), find one (C_M ≺ 0 on held-out states). Without the stop the steps go on
    moving W after the terms vanish, and where they end depends on the CPU's rounding."""
    system = Linear()
    K0 = torch.tensor([[1.5, 0.7]])

    def policy(x_, x_ref_, u_ref_, t_):
        return -(x_ - x_ref_) @ K0.T.to(x_)

    torch.manual_seed(0)
    cmg = MetricGenerator.for_system(system, stochastic=False)
    optimiser = torch.optim.Adam(cmg.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(5)
    config = CCMLossConfig(pd_form="max", w2_squared=True)

    def batch(count):
        x = (torch.rand(count, 2, generator=generator) * 2 - 1) * 3
        return x, torch.zeros_like(x), torch.zeros(count, 1)

    for _ in range(300):
        x, x_ref, u_ref = batch(256)
        loop = closed_loop(system, x, x_ref, u_ref, policy).detached()
        loss = ccm_loss(cmg.W, loop, x, x - x_ref, config, generator=generator)
        if float(sum(v for k, v in loss.parts.items() if k != "entropy")) <= 1e-3:
            break
        optimiser.zero_grad()
        loss.total.backward()
        optimiser.step()
    else:
        pytest.fail("the CCM terms did not reach 1e-3 in 300 steps")
    x, x_ref, u_ref = batch(2048)
    loop = closed_loop(system, x, x_ref, u_ref, policy).detached()
    with torch.no_grad():
        C_M = ccm_residuals(cmg.W, loop, x, LAM).C_M
    assert bool((torch.linalg.eigvalsh(C_M)[:, -1] < 0).all())


@pytest.mark.parametrize("name", ["car", "pvtol", "neurallander"])
def test_structured_metric_makes_C_W2_vanish(name):
    system = make_system(name)
    generator = torch.Generator().manual_seed(31)
    x = random_states(system, 16, generator)
    x_ref, u_ref = _reference(system, x, generator)
    loop = closed_loop(system, x, x_ref, u_ref).detached()
    free = _cmg(system)
    structured = _cmg(system, structured=True)
    sample = structured.sampler(x, generator)
    for W_fn in (structured.W, sample):
        C_W2 = ccm_residuals(W_fn, loop, x, LAM).C_W2.detach()
        assert float(C_W2.abs().max()) < 1e-9
    # The free W of the same shape does not: the structure, not the system, does it.
    assert float(ccm_residuals(free.W, loop, x, LAM).C_W2.abs().max()) > 1e-3
    # W stays symmetric positive definite above its floor.
    W = structured.W(x)
    torch.testing.assert_close(W, W.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(W)
    assert bool((eig >= structured.config.w_lb - 1e-9).all())


def test_structured_metric_needs_a_constant_coordinate_aligned_B():
    from cac.certificates.metric import unactuated_coordinates

    assert unactuated_coordinates(make_system("car")) == (0, 1)
    assert unactuated_coordinates(make_system("pvtol")) == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="needs a constant B"):
        MetricGenerator.for_system(make_system("turtlebot"), structured=True)


def test_structured_metric_checkpoint_round_trip(tmp_path):
    car = make_system("car")
    cmg = MetricGenerator.for_system(car, structured=True)
    save_metric(tmp_path / "m.pt", cmg)
    loaded = load_metric(tmp_path / "m.pt")
    assert loaded.config.unactuated == (0, 1)
    x = random_states(car, 5, torch.Generator().manual_seed(2)).float()
    torch.testing.assert_close(loaded.W(x), cmg.W(x))


def _penalty(system, x, x_ref, u_ref, t, plant=None):
    """The actor's certificate penalty (weight 3, ε = 0.05, m̄ = 2) of a fresh policy at the
    given states of one seed under a fresh CMG: (penalty, the PPO stack, the CMG, the policy)."""
    from cac.algos.cac import actor_certificate_penalty
    from cac.models.policy import Critic, GaussianPolicy, PolicyConfig
    from cac.rl.ppo import PPO, PPOConfig
    from cac.sim.tracking import Observation

    policy = GaussianPolicy(PolicyConfig(system.name), system)
    stack = PPO(policy, Critic(system), PPOConfig()).stack
    cmg = MetricGenerator.for_system(system)
    with torch.no_grad():
        terms = feedback_terms(cmg.W, closed_loop(system, x, x_ref, u_ref), x, LAM)
    obs = Observation(*(a.unsqueeze(0) for a in (x, x_ref, u_ref, t)))
    penalty = actor_certificate_penalty(
        obs,
        stack.features(obs),
        feedback_jacobian(policy.encoder, x, x_ref, u_ref, t).detach().unsqueeze(0),
        terms._make(a.unsqueeze(0) for a in terms),
        torch.tensor([2.0]),
        weight=3.0,
        margin=0.05,
        plant=plant,
    )(stack)
    return penalty, stack, cmg, policy


def test_actor_certificate_penalty_is_the_certificate_of_the_current_policy():
    """The penalty equals relu(λ_max(C_M)/m̄ + ε) of Eq. (3) with the policy's u and K taken by
    closed_loop, and its gradient reaches the actor (through u and K) but not the critic."""
    tb = make_system("turtlebot")
    generator = torch.Generator().manual_seed(9)
    torch.manual_seed(9)
    x = random_states(tb, 6, generator).float()
    x_ref, u_ref = (a.float() for a in _reference(tb, x.double(), generator))
    t = torch.rand(6, 1, generator=generator)
    penalty, stack, cmg, policy = _penalty(tb, x, x_ref, u_ref, t)

    loop = closed_loop(tb, x, x_ref, u_ref, policy.mean, t)
    with torch.no_grad():
        C_M = ccm_residuals(cmg.W, loop, x, LAM).C_M
    expected = 3.0 * torch.relu(torch.linalg.eigvalsh(C_M)[:, -1] / 2.0 + 0.05).mean()
    assert penalty.shape == (1,) and expected > 0
    torch.testing.assert_close(penalty[0], expected, rtol=1e-4, atol=1e-5)
    grads = torch.autograd.grad(penalty.sum(), stack.leaves, allow_unused=True)
    reached = {
        (slot.part, g is not None and bool(g.abs().max() > 0))
        for slot, g in zip(stack.slots, grads, strict=True)
        if "weight" in slot.name
    }
    assert reached == {(0, True), (1, False)}


def test_actor_certificate_penalty_on_the_applied_loop_has_no_gain_where_saturated():
    """With ``plant``, u* far above U saturates every input: the penalty is the certificate of
    the constant control u_max without gain (closed_loop's open loop there), and no gradient
    reaches the actor."""
    car = make_system("car")
    generator = torch.Generator().manual_seed(4)
    torch.manual_seed(4)
    x = random_states(car, 6, generator).float()
    x_ref, _ = (a.float() for a in _reference(car, x.double(), generator))
    u_ref = (10 * car.u_max).float().expand(6, -1)
    t = torch.rand(6, 1, generator=generator)
    penalty, stack, cmg, _ = _penalty(car, x, x_ref, u_ref, t, plant=car)

    u_max = car.u_max.float().expand(6, -1)
    with torch.no_grad():
        C_M = ccm_residuals(cmg.W, closed_loop(car, x, x_ref, u_max), x, LAM).C_M
    expected = 3.0 * torch.relu(torch.linalg.eigvalsh(C_M)[:, -1] / 2.0 + 0.05).mean()
    assert expected > 0
    torch.testing.assert_close(penalty[0], expected, rtol=1e-4, atol=1e-5)
    grads = torch.autograd.grad(penalty.sum(), stack.leaves, allow_unused=True)
    assert all(g is None or bool(g.abs().max() == 0) for g in grads)


def test_relative_C_M_is_C_M_in_the_metric():
    """In the metric the term is relu(max eig(W·C_M)): the rates along the generalised
    eigenvectors, which a constant metric's scale does not change; Eq. 9's term shrinks as 1/c
    when W grows to c·W (M = W⁻¹ shrinks)."""
    system = Linear()
    x = torch.zeros(4, system.n, dtype=torch.float64)
    loop = closed_loop(system, x, x, torch.zeros(4, system.m, dtype=torch.float64)).detached()
    config = CCMLossConfig(pd_form="max", margin=0.0, lam=2.0)
    W0 = torch.tensor([[0.5, 0.1], [0.1, 0.2]], dtype=torch.float64)
    terms = {}
    for c in (1.0, 10.0):

        def W_fn(x_, W=c * W0):
            return W.expand(x_.shape[0], -1, -1)

        absolute = ccm_loss(W_fn, loop, x, x, config)
        relative = ccm_loss(W_fn, loop, x, x, dataclasses.replace(config, relative_C_M=True))
        C_M = absolute.residuals.C_M[0]
        rates = torch.linalg.eigvals(c * W0 @ C_M).real
        assert float(rates.max()) > 0  # λ = 2 is faster than this open loop contracts
        assert float(relative.parts["pd_M"]) == pytest.approx(float(rates.max()))
        assert float(absolute.parts["pd_M"]) == pytest.approx(
            float(torch.linalg.eigvalsh(C_M).max())
        )
        terms[c] = (float(absolute.parts["pd_M"]), float(relative.parts["pd_M"]))
    assert terms[10.0][0] == pytest.approx(terms[1.0][0] / 10)
    assert terms[10.0][1] == pytest.approx(terms[1.0][1])
