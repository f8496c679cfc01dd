import json

import pytest
import torch

from cac.algos.fit_dynamics import (
    DynamicsConfig,
    StepOnlySimulator,
    collect_transitions,
    fit_dynamics,
    load_dynamics,
    save_dynamics,
)
from cac.models.dynamics import DynamicsModel, LearnedSystem
from cac.sim.tracking import TrackingEnv
from cac.systems import make_system
from tests.linear import LINEAR_SPEC, Linear


def test_collector_labels_are_exact_finite_differences():
    sim = StepOnlySimulator(make_system("car"), 64)
    data = collect_transitions(sim, 500, 0.5, seed=0)
    assert data.x.shape == (500, 4) and data.u.shape == (500, 2)
    # For the car, Euler steps are exact in ẋ: the labels equal f(x) + B(x)u.
    car = make_system("car")
    torch.testing.assert_close(data.xdot, car.xdot(data.x, data.u), atol=1e-4, rtol=1e-4)


def test_learner_refuses_a_true_system_or_its_environment():
    car = make_system("car")
    with pytest.raises(TypeError, match="never see the true f and B"):
        collect_transitions(car, 10, 0.5, 0)
    with pytest.raises(TypeError, match="never see the true f and B"):
        collect_transitions(TrackingEnv(car, 4), 10, 0.5, 0)


def test_learner_calls_the_dynamics_only_through_the_simulator():
    sim = StepOnlySimulator(Linear(), 32)
    inside = {"simulator": False, "steps": 0}

    def guarded(method):
        def call(*args):
            inside["simulator"] = True
            inside["steps"] += 1
            try:
                return method(*args)
            finally:
                inside["simulator"] = False

        return call

    sim.reset, sim.step = guarded(sim.reset), guarded(sim.step)
    original_f = Linear.f

    def f(self, x):
        assert inside["simulator"], "the learner called f outside the simulator"
        return original_f(self, x)

    Linear.f = f
    try:
        config = DynamicsConfig(
            system="linear", steps=5, train_transitions=200, heldout_transitions=50, hidden=(8,)
        )
        fit_dynamics(config, sim)
    finally:
        Linear.f = original_f
    assert inside["steps"] > 2


def test_recovers_a_linear_system():
    sim = StepOnlySimulator(Linear(), 256)
    config = DynamicsConfig(
        system="linear",
        steps=1500,
        train_transitions=20_000,
        heldout_transitions=2_000,
        hidden=(64, 64),
        lr=3e-3,
    )
    result = fit_dynamics(config, sim)
    assert result.metrics["heldout_rel_error"] < 0.05
    learned = LearnedSystem(LINEAR_SPEC, result.model)
    x = torch.tensor([[0.5, -0.2], [-0.3, 0.4]])
    expected_f = torch.tensor([[-0.2, -0.5 + 0.1], [0.4, 0.3 - 0.2]])
    with torch.no_grad():
        torch.testing.assert_close(learned.f(x), expected_f, atol=0.05, rtol=0)
        torch.testing.assert_close(
            learned.B(x), torch.tensor([[[0.0], [1.0]]]).expand(2, 2, 1), atol=0.05, rtol=0
        )


def test_learned_system_has_the_interface_of_a_true_one():
    car = make_system("car")
    learned = LearnedSystem(car.spec, DynamicsModel(4, 2, (16,)))
    x = torch.randn(5, 4)
    assert learned.f(x).shape == (5, 4) and learned.B(x).shape == (5, 4, 2)
    Bp, B = learned.B_perp(x), learned.B(x)
    assert Bp.shape == (5, 4, 2)
    torch.testing.assert_close(Bp.mT @ B, torch.zeros(5, 2, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(learned.x_max, car.x_max)
    with pytest.raises(ValueError, match="do not match car"):
        LearnedSystem(car.spec, DynamicsModel(3, 2, (8,)))


def test_save_load_round_trip_and_bad_files(tmp_path):
    config = DynamicsConfig(
        system="pvtol", steps=3, train_transitions=300, heldout_transitions=50, hidden=(8,)
    )
    result = fit_dynamics(config, StepOnlySimulator(make_system("pvtol"), 16))
    save_dynamics(tmp_path, config, result)
    loaded = load_dynamics(tmp_path)
    x = torch.randn(4, 6)
    with torch.no_grad():
        torch.testing.assert_close(loaded.f(x), result.model.f(x))
    assert json.loads((tmp_path / "metrics.json").read_text())["system"] == "pvtol"
    (tmp_path / "model.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot load the dynamics model"):
        load_dynamics(tmp_path)
    with pytest.raises(FileNotFoundError, match="holds no dynamics model"):
        load_dynamics(tmp_path / "missing")
    for text, message in (("[1, 2]", "not a dynamics config"), ("{oops", "is not valid JSON")):
        (tmp_path / "config.json").write_text(text)
        with pytest.raises(ValueError, match=message):
            load_dynamics(tmp_path)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="batch_size must be at least 1"):
        DynamicsConfig(batch_size=0)
    with pytest.raises(ValueError, match="seed must be an integer"):
        DynamicsConfig(seed=-1)
