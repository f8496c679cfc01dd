"""The metric fitted to a frozen controller (``cac certify --fit-steps``)."""

import json

import pytest
import torch

from cac.certificates.ccm import ccm_residuals, closed_loop
from cac.certificates.fit import (
    MetricFitConfig,
    feedback_metric_loss,
    fit_feedback_metric,
    fresh_metric,
)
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


def test_fit_cannot_certify_a_loop_slower_than_the_rate():
    """Open loop, A's eigenvalues have real part −0.25 > −λ: the mode e^{−0.25t} decays more
    slowly than any metric of bounded condition could show at λ = 0.5, so no state is certified
    however long the fit runs."""
    system = Linear()
    torch.manual_seed(0)
    cmg = MetricGenerator.for_system(system, stochastic=False)
    config = MetricFitConfig(steps=200, batch=256, lr=3e-3)
    fit = fit_feedback_metric(
        cmg, system, _states(512, 1), None, LAM, config, torch.Generator().manual_seed(2)
    )
    assert fit.fraction_before == fit.fraction_after == 0.0


def test_fit_loss_rate_does_not_change_with_the_metrics_scale():
    """r = λ_max(LᵀC_M L): C_M of c·W is C_M/c and L becomes √c·L, so r is the same."""
    system = Linear()
    cmg = MetricGenerator.for_system(system, stochastic=False).double()
    x = _states(64, 4).x.double()
    loop = closed_loop(system, x, torch.zeros_like(x), torch.zeros(64, 1).double(), _gain)
    with torch.no_grad():
        _, rate = feedback_metric_loss(cmg.W, loop, x, LAM, 0.05, 1e6)
        _, scaled = feedback_metric_loss(lambda x_: 7.0 * cmg.W(x_), loop, x, LAM, 0.05, 1e6)
    torch.testing.assert_close(scaled, rate)
    # r < 0 exactly where C_M ≺ 0 (Sylvester's law of inertia).
    C_M = ccm_residuals(cmg.W, loop, x, LAM).C_M.detach()
    assert torch.equal(rate < 0, torch.linalg.eigvalsh(C_M)[:, -1] < 0)


def test_fresh_metric_is_drawn_from_its_seed_alone():
    system = Linear()
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    a, b, c = (fresh_metric(system, seed) for seed in (4, 4, 5))
    assert torch.equal(torch.random.get_rng_state(), state)
    x = _states(8, 0).x
    assert torch.equal(a.W(x), b.W(x)) and not torch.equal(a.W(x), c.W(x))


@pytest.mark.parametrize("value", [0, -1])
def test_fit_config_refuses_bad_steps(value):
    with pytest.raises(ValueError, match="steps must be at least 1"):
        MetricFitConfig(steps=value)


def test_certify_fits_a_fresh_metric_to_a_policy_and_saves_it(tmp_path, capsys):
    from cac.models.policy import GaussianPolicy, PolicyConfig, save_policy

    policy = tmp_path / "policy.pt"
    save_policy(policy, GaussianPolicy(PolicyConfig("car")))
    saved = tmp_path / "fitted.pt"
    argv = ["certify", "--policy", str(policy), "--fit-steps", "3", "--fit-states", "64"]
    argv += ["--samples", "32", "--lam", "0.3", "--save-metric", str(saved), "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    fit = report["fit"]
    assert (fit["steps"], fit["states"], fit["bank"]) == (3, 64, "validation")
    assert fit["start"] == "fresh" and report["dynamics"] == "true system"
    assert report["trajectory"]["true"]["states"] == 32
    assert load_metric(saved).config.system == "car" and metric_lam(saved) == 0.3
    # The saved metric is the one certified: certifying it again gives the same fractions.
    again = ["certify", "--metric", str(saved), "--policy", str(policy), "--samples", "32"]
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
