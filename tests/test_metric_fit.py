"""The metric fitted to a frozen controller (``cac certify --fit-steps``)."""

import json

import pytest
import torch

from cac.certificates.ccm import Residuals, ccm_residuals, closed_loop
from cac.certificates.fit import (
    MetricFitConfig,
    feedback_metric_loss,
    fit_feedback_metric,
    fresh_metric,
)
from cac.certificates.losses import in_the_metric
from cac.certificates.metric import MetricGenerator, load_metric, metric_lam
from cac.cli import main
from cac.sim.tracking import Observation
from tests.linear import Linear

LAM = 0.5
K0 = torch.tensor([[1.5, 0.7]])


def _gain(x, x_ref, u_ref, t):
    return -(x - x_ref) @ K0.T.to(x)


def _states(count, seed):
    generator = torch.Generator().manual_seed(seed)
    x = (torch.rand(count, 2, generator=generator) * 2 - 1) * 3
    return Observation(x, torch.zeros_like(x), torch.zeros(count, 1), torch.zeros(count, 1))


def test_fit_certifies_a_linear_closed_loop_that_contracts():
    """A − BK of ẋ = Ax + Bu, u = −K(x − x*), is Hurwitz with rate 0.6 > λ = 0.5, so a CCM
    exists: the fit finds one from a fresh metric, on the fitted and on held-out states."""
    system = Linear()
    torch.manual_seed(0)
    cmg = MetricGenerator.for_system(system, stochastic=False)
    config = MetricFitConfig(steps=400, batch=256, lr=3e-3)
    fit = fit_feedback_metric(
        cmg, system, _states(1024, 1), _gain, LAM, config, torch.Generator().manual_seed(2)
    )
    assert fit.steps == 400 and fit.states == 1024
    assert fit.fraction_after == 1.0 and fit.loss_after < fit.loss_before
    held_out = _states(2048, 3)
    loop = closed_loop(system, *held_out[:3], _gain).detached()
    with torch.no_grad():
        C_M = ccm_residuals(cmg.W, loop, held_out.x, LAM).C_M
    assert bool((torch.linalg.eigvalsh(C_M)[:, -1] < 0).all())


def test_no_fit_certifies_the_equilibrium_of_a_loop_slower_than_the_rate():
    """Open loop, A's eigenvalues have real part −0.25 > −λ = −0.5. At the equilibrium x = 0,
    ẋ = 0, so Ṁ = 0 and C_M = sym(MA) + 2λM, which no M ≻ 0 makes ≺ 0 (Lyapunov): the fitted
    metric certifies neither the equilibrium nor, before the fit, any state. (Away from it, a
    metric that grows along the flow can show C_M ≺ 0 pointwise: the fit may certify some.)"""
    system = Linear()
    cmg = fresh_metric(system, 0)
    config = MetricFitConfig(steps=200, batch=256, lr=3e-3)
    fit = fit_feedback_metric(
        cmg, system, _states(512, 1), None, LAM, config, torch.Generator().manual_seed(2)
    )
    assert fit.fraction_before == 0.0 and fit.fraction_after < 1.0
    origin = torch.zeros(1, 2)
    loop = closed_loop(system, origin, origin, torch.zeros(1, 1))
    with torch.no_grad():
        _, rate = feedback_metric_loss(cmg.W, loop, origin, LAM, 0.05, 10.0)
    assert float(rate) >= 2 * (LAM - 0.25) - 1e-4


def test_the_rate_in_the_metric_keeps_the_sign_and_ignores_a_constant_scale():
    """in_the_metric: LᵀC_M L with W = LLᵀ is congruent to C_M (same inertia, Sylvester), and
    for c·W the residual C_M is C_M/c while L is √c·L, so it is unchanged."""
    generator = torch.Generator().manual_seed(0)
    G = torch.randn(256, 3, 3, generator=generator, dtype=torch.float64)
    W = G @ G.transpose(-1, -2) + 0.1 * torch.eye(3, dtype=torch.float64)
    H = torch.randn(256, 3, 3, generator=generator, dtype=torch.float64)
    C_M = H + H.transpose(-1, -2) - 1.5 * torch.eye(3, dtype=torch.float64)
    top = torch.linalg.eigvalsh(C_M)[:, -1]
    assert bool((top < 0).any()) and bool((top > 0).any())

    def residuals(scale):
        return Residuals(scale * W, torch.linalg.inv(scale * W), C_M / scale, None, None)

    rate = torch.linalg.eigvalsh(in_the_metric(residuals(1.0)))
    torch.testing.assert_close(torch.linalg.eigvalsh(in_the_metric(residuals(7.0))), rate)
    assert torch.equal(rate[:, -1] < 0, top < 0)
    # The eigenvalues are those of W·C_M.
    WC = torch.linalg.eigvals(W @ C_M).real.sort(dim=-1).values
    torch.testing.assert_close(WC, rate)


def test_fit_loss_rate_is_that_of_the_residuals():
    """feedback_metric_loss's r on a real closed loop is in_the_metric of ccm_residuals, and a
    constant factor on W leaves it unchanged."""
    system = Linear()
    cmg = fresh_metric(system, 3).double()
    x = _states(64, 4).x.double()
    loop = closed_loop(system, x, torch.zeros_like(x), torch.zeros(64, 1).double(), _gain)
    with torch.no_grad():
        _, rate = feedback_metric_loss(cmg.W, loop, x, LAM, 0.05, 1e6)
        _, scaled = feedback_metric_loss(lambda x_: 7.0 * cmg.W(x_), loop, x, LAM, 0.05, 1e6)
        res = ccm_residuals(cmg.W, loop, x, LAM)
    torch.testing.assert_close(scaled, rate)
    torch.testing.assert_close(rate, torch.linalg.eigvalsh(in_the_metric(res))[:, -1])


def test_fresh_metric_is_drawn_from_its_seed_alone():
    system = Linear()
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    a, b, c = (fresh_metric(system, seed) for seed in (4, 4, 5))
    assert torch.equal(torch.random.get_rng_state(), state)
    x = _states(8, 0).x
    assert torch.equal(a.W(x), b.W(x)) and not torch.equal(a.W(x), c.W(x))


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("steps", 0, "steps must be at least 1"),
        ("batch", -1, "batch must be at least 1"),
        ("lr", 0.0, "lr must be positive"),
        ("w_ub", float("nan"), "w_ub must be positive"),
        ("margin", -0.1, "margin must be non-negative"),
    ],
)
def test_fit_config_names_a_bad_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        MetricFitConfig(**{field: value})


def test_certify_fits_a_fresh_metric_to_a_policy_and_saves_it(tmp_path, capsys):
    from cac.models.policy import GaussianPolicy, PolicyConfig, save_policy

    policy = tmp_path / "policy.pt"
    save_policy(policy, GaussianPolicy(PolicyConfig("car")))
    saved = tmp_path / "fitted.pt"
    argv = ["certify", "--policy", str(policy), "--fit-steps", "3", "--fit-states", "64"]
    argv += ["--samples", "32", "--lam", "0.3", "--save-metric", str(saved), "--json"]
    argv += ["--episodes", "5"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    fit = report["fit"]
    assert (fit["steps"], fit["states"], fit["bank"]) == (3, 64, "validation")
    assert fit["start"] == "fresh" and report["dynamics"] == "true system"
    assert report["trajectory"]["true"]["states"] == 32
    assert report["episodes"]["episodes"] == 5
    assert set(report["episodes"]) == {"episodes", "euclidean", "metric"}
    assert load_metric(saved).config.system == "car" and metric_lam(saved) == 0.3
    # The saved metric is the one certified: certifying it again gives the same fractions.
    again = ["certify", "--metric", str(saved), "--policy", str(policy), "--samples", "32"]
    again += ["--episodes", "5"]
    assert main([*again, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trajectory"] == report["trajectory"]
    # Nothing is overwritten without --force.
    before = saved.read_bytes()
    assert main(argv) == 2
    assert f"{saved} exists" in capsys.readouterr().err
    assert saved.read_bytes() == before
    # The fresh metric's weights come from --seed: the same command gives the same report.
    assert main([*argv, "--force"]) == 0
    assert json.loads(capsys.readouterr().out) == report


def test_certify_without_a_metric_needs_a_fit(tmp_path, capsys):
    assert main(["certify", "--policy", str(tmp_path / "p.pt")]) == 2
    assert "give --metric, or --fit-steps" in capsys.readouterr().err
    argv = ["certify", "--metric", "m.pt", "--save-metric", str(tmp_path / "x.pt")]
    assert main(argv) == 2
    assert "--save-metric saves a fitted metric" in capsys.readouterr().err
    assert main(["certify", "--fit-steps", "2"]) == 2
    assert "name the system" in capsys.readouterr().err


def test_certify_fits_a_runs_metric_under_its_model_and_leaves_the_file(tmp_path, capsys):
    from cac.certificates.metric import save_metric
    from cac.models.policy import GaussianPolicy, PolicyConfig, save_policy
    from cac.systems import make_system

    dyn = tmp_path / "dyn"
    fit = ["fit-dynamics", "--system", "car", "--out", str(dyn), "--steps", "3"]
    assert main([*fit, "--transitions", "500", "--json"]) == 0
    capsys.readouterr()
    metric, policy = tmp_path / "metric.pt", tmp_path / "policy.pt"
    save_metric(metric, MetricGenerator.for_system(make_system("car")), 0.5)
    save_policy(policy, GaussianPolicy(PolicyConfig("car")))
    before = metric.read_bytes()
    argv = ["certify", "--dynamics", str(dyn), "--metric", str(metric), "--policy", str(policy)]
    argv += ["--fit-steps", "2", "--fit-states", "32", "--samples", "16", "--episodes", "0"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"metric fitted to the controller's smooth loop ({metric}, 2 steps under {dyn}" in text
    assert "W span" in text and "applied" in text
    assert metric.read_bytes() == before
    assert main([*argv, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["metric"] == "fitted (not saved)" and report["fit"]["start"] == str(metric)
    assert report["fit"]["loop"] == "smooth"
    assert main([*argv, "--json", "--fit-loop", "applied"]) == 0
    assert json.loads(capsys.readouterr().out)["fit"]["loop"] == "applied"
    # Another --seed draws other states: the fit and its report differ.
    assert main([*argv, "--json", "--seed", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["fit"] != report["fit"]


def test_certify_fit_flags_need_a_fit(tmp_path, capsys):
    for extra in (["--fit-states", "10"], ["--fit-lr", "0.01"], ["--fit-loop", "applied"]):
        assert main(["certify", "--metric", "m.pt", *extra]) == 2
        assert "sets the fit: give --fit-steps too" in capsys.readouterr().err
    (tmp_path / "d").mkdir()
    argv = ["certify", "--fit-steps", "1", "--save-metric", str(tmp_path / "d"), "--force"]
    assert main(argv) == 2
    assert "is a directory" in capsys.readouterr().err


def test_realised_contraction_of_a_constant_linear_loop_is_that_of_its_euler_step():
    """u = −K(x − x*) on ẋ = Ax + Bu, unsaturated: the Jacobian is J = A − BK at every state,
    so over T Euler steps Φ_T = (I + dt·J)ᵀ and the realised rates are −ln σ_max(Φ_T) / (T·dt),
    Euclidean, and with a constant W = LLᵀ, −ln σ_max(L⁻¹Φ_T L) / (T·dt). Where the control
    saturates, K drops out and the loop is A's; where the clip to X holds a coordinate, its row
    is zero."""
    from cac.certificates.statistics import realised_contraction

    system, dt = Linear(), 0.05
    steps = torch.tensor([40, 7, 25])
    E, K = 3, 41
    x = (torch.rand(E, K, 2, generator=torch.Generator().manual_seed(0)) - 0.5) * 1.0
    zeros = torch.zeros(E, K, 1)
    W0 = torch.tensor([[2.0, 0.3], [0.3, 1.0]])

    class Constant:
        def W(self, x_):
            return W0.expand(x_.shape[0], 2, 2)

    def rates(J, W):
        L = torch.linalg.cholesky(W)
        euclid, metric = [], []
        for T in steps.tolist():
            Phi = torch.linalg.matrix_power(torch.eye(2) + dt * J, T)
            euclid.append(-torch.log(torch.linalg.matrix_norm(Phi, ord=2)) / (T * dt))
            gain = torch.linalg.solve(L, Phi @ L)
            metric.append(-torch.log(torch.linalg.matrix_norm(gain, ord=2)) / (T * dt))
        return {"euclidean": torch.stack(euclid), "metric": torch.stack(metric)}

    J = (Linear.A - Linear.constant_B @ K0.double()).float()
    for states, loop_J in ((x, J), (x + 40.0, Linear.A.float())):
        trajectory = Observation(states, torch.zeros_like(states), zeros, zeros)
        report = realised_contraction(system, Constant(), trajectory, steps, _gain, dt, 0.5)
        assert report["episodes"] == 3
        for name, expected in rates(loop_J, W0).items():
            got = report[name]
            median = torch.tensor(got["rate_median"])
            torch.testing.assert_close(median, expected.median(), atol=1e-4, rtol=1e-4)
            assert got["fraction_at_lam"] == float((expected >= 0.5).float().mean())
    with pytest.raises(ValueError, match="at least one step and its final state"):
        realised_contraction(system, None, trajectory, torch.tensor([41, 1, 1]), _gain, dt, 0.5)
    # A step the clip to X stops (p = 49.99, v = 5 leaves p ≤ 50) forgets p's perturbation:
    # Φ = diag(0, 1)(I + dt·A), the control saturated.
    edge = torch.tensor([[[49.99, 5.0], [50.0, 5.0]]])
    one = Observation(edge, torch.zeros_like(edge), torch.zeros(1, 2, 1), torch.zeros(1, 2, 1))
    report = realised_contraction(system, None, one, torch.tensor([1]), _gain, dt, 0.5)
    Phi = torch.diag(torch.tensor([0.0, 1.0])) @ (torch.eye(2) + dt * Linear.A.float())
    expected = -torch.log(torch.linalg.matrix_norm(Phi, ord=2)) / dt
    torch.testing.assert_close(torch.tensor(report["euclidean"]["rate_median"]), expected)


def test_the_applied_loop_has_no_gain_on_a_saturated_input():
    """clip_U(u) and diag(1[u inside U])·K, for any leading dimensions; a saturated input
    passes no gradient to u or K."""
    from cac.certificates.ccm import applied_control

    system = Linear()  # U = [−2, 2]
    u = torch.tensor([[[1.5], [2.5]], [[-3.0], [-2.0]]], requires_grad=True)  # (S, P, m)
    K = torch.ones(2, 2, 1, 2, requires_grad=True)
    clipped, gain = applied_control(system, u, K)
    torch.testing.assert_close(clipped, torch.tensor([[[1.5], [2.0]], [[-2.0], [-2.0]]]))
    inside = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    torch.testing.assert_close(gain, inside[..., None, None].expand(2, 2, 1, 2))
    du, dK = torch.autograd.grad((clipped.sum() + gain.sum()), (u, K))
    torch.testing.assert_close(du, inside[..., None])
    torch.testing.assert_close(dK, inside[..., None, None].expand(2, 2, 1, 2))
    # Row by row: with two inputs, only the saturated one loses its gain.
    from cac.systems import make_system

    car = make_system("car")
    u = torch.stack([car.u_max * 2, car.u_max * 0.5]).T.float()  # (m = 2, 2): one of each
    K = torch.ones(2, 2, car.n)
    clipped, gain = applied_control(car, u, K)
    torch.testing.assert_close(clipped[:, 0], car.u_max.float())
    torch.testing.assert_close(clipped[:, 1], u[:, 1])
    torch.testing.assert_close(gain[:, 0], torch.zeros(2, car.n))
    torch.testing.assert_close(gain[:, 1], torch.ones(2, car.n))


def test_the_applied_certificate_is_the_open_loops_where_the_control_saturates():
    """With a constant M solving (J + λI)ᵀM + M(J + λI) = −I for J = A − BK (Hurwitz at rate
    0.6 > λ = 0.5), C_M ≺ 0 on the smooth loop everywhere. Where u = −Kx saturates, the plant
    runs A, whose rate 0.25 < λ no constant metric certifies: the applied certificate fails
    there and only there."""
    from cac.certificates.statistics import condition_stats

    system = Linear()
    eye = torch.eye(2, dtype=torch.float64)
    J_T = (Linear.A - Linear.constant_B @ K0.double() + LAM * eye).T.contiguous()
    lyapunov = torch.kron(eye, J_T) + torch.kron(J_T, eye)  # vec(JᵀM + MJ), column-major
    M = torch.linalg.solve(lyapunov, -eye.T.reshape(-1)).reshape(2, 2).T
    W0 = torch.linalg.inv(M).float()

    class Constant:
        def W(self, x_):
            return W0.expand(x_.shape[0], 2, 2)

    for scale, saturated in ((0.3, 0.0), (30.0, 1.0)):  # |Kx| ≤ 0.66 < 2, or ≥ 2 almost surely
        states = _states(256, 3)
        states = states._replace(x=states.x * scale)
        stats = condition_stats(system, Constant(), states, _gain, LAM)
        assert stats["C_M_negative_fraction"] == 1.0
        assert stats["saturated_fraction"] == pytest.approx(saturated, abs=0.02)
        assert stats["C_M_applied_negative_fraction"] == pytest.approx(1 - saturated, abs=0.02)


def test_the_fit_takes_the_loop_it_is_asked_for():
    """With a metric fitted to the smooth loop of u = −Kx, which saturates on part of
    [−3, 3]², the fit's starting fractions are condition_stats' smooth and applied
    certificates of that metric, which differ there."""
    import copy

    from cac.certificates.statistics import condition_stats

    system = Linear()
    cmg = fresh_metric(system, 0)
    config = MetricFitConfig(steps=400, batch=256, lr=3e-3)
    fit_feedback_metric(cmg, system, _states(1024, 1), _gain, LAM, config, torch.Generator())
    states = _states(512, 4)
    before = {}
    for loop in ("smooth", "applied"):
        config = MetricFitConfig(steps=1, lr=1e-9, loop=loop)
        fit = fit_feedback_metric(
            copy.deepcopy(cmg), system, states, _gain, LAM, config, torch.Generator()
        )
        before[loop] = fit.fraction_before
    stats = condition_stats(system, cmg, states, _gain, LAM)
    assert stats["saturated_fraction"] > 0.1
    assert before["smooth"] == stats["C_M_negative_fraction"] == 1.0
    assert before["applied"] == stats["C_M_applied_negative_fraction"] < 1.0
    with pytest.raises(ValueError, match="loop must be one of smooth, applied"):
        MetricFitConfig(loop="clipped")


def test_realised_contraction_of_a_fast_expanding_loop_neither_overflows_nor_loses_its_rate():
    """u = −Kx with K = (0, −180.5) gives J = [[0, 1], [−1, 180]], so I + dt·J has spectral
    radius ~10: over 40 steps Φ_T ~ 10⁴⁰ overflows float32. The rate is still the float64
    closed form −ln σ_max((I + dt·J)⁴⁰) / (40·dt) ≈ −ln 10 / dt."""
    from cac.certificates.statistics import realised_contraction

    system, dt, T = Linear(), 0.05, 40
    K = torch.tensor([[0.0, -180.5]])

    def steep(x, x_ref, u_ref, t):
        return -(x - x_ref) @ K.T.to(x)

    x = torch.full((1, T + 1, 2), 1e-4)  # |u| ≤ 0.02: no saturation, well inside X
    zeros = torch.zeros(1, T + 1, 1)
    trajectory = Observation(x, torch.zeros_like(x), zeros, zeros)
    report = realised_contraction(system, None, trajectory, torch.tensor([T]), steep, dt, 0.5)
    J = Linear.A - Linear.constant_B @ K.double()
    Phi = torch.linalg.matrix_power(torch.eye(2, dtype=torch.float64) + dt * J, T)
    expected = -torch.log(torch.linalg.matrix_norm(Phi, ord=2)) / (T * dt)
    assert float(expected) < -40
    got = torch.tensor(report["euclidean"]["rate_median"], dtype=torch.float64)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_fit_traces_its_fraction_by_quarters_and_the_report_says_when_still_rising():
    """The trace holds the fraction after each quarter of the steps and ends at
    ``fraction_after``; ``cac certify``'s text flags a fit that gained ≥ 1 point over its last
    quarter."""
    from cac.certificates.fit import still_rising
    from cac.experiments.certify import format_report

    system = Linear()

    def fitted(steps):
        config = MetricFitConfig(steps=steps, batch=256, lr=1e-3)
        states, generator = _states(1024, 1), torch.Generator().manual_seed(2)
        return fit_feedback_metric(
            fresh_metric(system, 0), system, states, _gain, LAM, config, generator
        )

    fit = fitted(40)
    assert [step for step, _ in fit.trace] == [10, 20, 30, 40]
    assert fit.trace[-1][1] == fit.fraction_after and fit.trace == fitted(40).trace
    # The evaluations between steps leave the fit alone: 30 steps (evaluated at 7, 15, 22) end
    # where the trace of 40 (evaluated at 10, 20) stands at its third quarter, a fraction
    # strictly between 0 and 1 here.
    assert 0 < fit.trace[2][1] < 1 and fitted(30).fraction_after == fit.trace[2][1]
    assert [step for step, _ in fitted(1).trace] == [1]

    assert still_rising([(500, 0.60), (1000, 0.62)])
    assert not still_rising([(500, 0.60), (1000, 0.605)]) and not still_rising([(1000, 0.9)])
    record = {"loop": "applied", "start": "fresh", "steps": 1000, "model": "true", "states": 8192}
    record |= {"bank": "validation", "fraction_before": 0.0, "fraction_after": 0.62}
    report = {"system": "linear", "lam": LAM, "controller": "policy mean", "conditions": ["C_M"]}
    report |= {"driftless": False, "uniform": {}, "trajectory": {}}
    rising = format_report({**report, "fit": {**record, "trace": [[750, 0.5], [1000, 0.62]]}})
    assert "still rising: 50.0% at step 750, 62.0% at 1000" in rising
    level = format_report({**report, "fit": {**record, "trace": [[750, 0.615], [1000, 0.62]]}})
    assert "still rising" not in level
