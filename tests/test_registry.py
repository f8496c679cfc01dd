"""A new algorithm is one class and one registry line: a toy one trains, resumes and evaluates."""

import json
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from cac.algos import registry
from cac.algos.base import RolloutAlgorithm
from cac.algos.config import TrainConfig
from cac.algos.loop import Trainer, load_checkpoint
from cac.algos.presets import preset_config
from cac.cli import main
from cac.eval.controllers import Controller, OpenLoop
from cac.rl.storage import Rollout
from cac.rundir import RunPaths
from cac.systems import make_system


class ZeroPolicy(nn.Module):
    """δu = 0 with a negligible exploration noise."""

    def __init__(self, m: int) -> None:
        super().__init__()
        self.register_buffer("sigma", torch.full((m,), 1e-8))

    def mean(self, x: Tensor, x_ref: Tensor, u_ref: Tensor, t: Tensor) -> Tensor:
        return torch.zeros(x.shape[0], self.sigma.shape[0])

    def std(self) -> Tensor:
        return self.sigma


class OpenLoopAlgorithm(RolloutAlgorithm):
    """Collects rollouts and learns nothing; its controller is the reference control alone."""

    def __init__(self, config, system, generators) -> None:
        super().__init__(config, system, generators)
        self.policy = ZeroPolicy(system.m)
        self.updates = 0

    def update(self, rollout: Rollout) -> dict[str, float]:
        self.updates += 1
        return {"updates": float(self.updates)}

    def state_dict(self) -> dict[str, Any]:
        return {"open_loop": {"updates": self.updates}}

    def load_state_dict(self, payload: dict[str, Any]) -> None:
        self.updates = payload["open_loop"]["updates"]

    def save_best(self, run: RunPaths, extra: dict[str, Any]) -> None:
        pass

    @classmethod
    def load_controller(cls, run: RunPaths, config: TrainConfig) -> Controller:
        return OpenLoop(make_system(config.system).m)


@pytest.fixture
def toy_registered(monkeypatch):
    monkeypatch.setattr(registry, "_ALGORITHMS", dict(registry._ALGORITHMS))
    registry.register_algorithm("open-loop", OpenLoopAlgorithm)


def test_a_registered_toy_algorithm_trains_resumes_and_evaluates(tmp_path, capsys, toy_registered):
    out = tmp_path / "toy"
    argv = ["train", "--system", "car", "--algo", "open-loop", "--preset", "smoke"]
    assert main([*argv, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["algo"] == "open-loop" and summary["env_steps"] > 0
    # The run directory is an ordinary one: cac eval scores the toy's controller...
    assert main(["eval", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mauc_mean"] == summary["mauc_mean"]
    # ... which is the built-in open-loop controller, so both give the same MAUC.
    assert main(["simulate", "--system", "car", "--out", str(tmp_path / "sim"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mauc_mean"] == summary["mauc_mean"]
    # The shared loop checkpointed the toy's own state and resumes it.
    config = preset_config("open-loop", "car", "smoke")
    updates = load_checkpoint(RunPaths.of(out).checkpoint)["open_loop"]["updates"]
    assert updates == summary["updates"]
    resumed = Trainer(config, out, resume=True, progress=False, log=lambda m: None)
    assert resumed.algorithm.updates == updates


def test_unknown_and_invalid_algorithms_are_refused():
    with pytest.raises(ValueError, match="unknown algo 'nope'; choose one of: cac, ppo"):
        TrainConfig(algo="nope")
    with pytest.raises(TypeError, match="not a subclass"):
        registry.register_algorithm("bad", dict)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="already registered"):
        registry.register_algorithm("cac", OpenLoopAlgorithm)


MY_ALGO = """
import torch
from torch import nn

from cac.algos.base import RolloutAlgorithm
from cac.eval.controllers import OpenLoop
from cac.systems import make_system


class ZeroPolicy(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.register_buffer("sigma", torch.full((m,), 1e-8))

    def mean(self, x, x_ref, u_ref, t):
        return torch.zeros(x.shape[0], self.sigma.shape[0])

    def std(self):
        return self.sigma


class OpenLoop_(RolloutAlgorithm):
    def __init__(self, config, system, generators):
        super().__init__(config, system, generators)
        self.policy = ZeroPolicy(system.m)

    def update(self, rollout):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, payload):
        pass

    def save_best(self, run, extra):
        pass

    @classmethod
    def load_controller(cls, run, config):
        return OpenLoop(make_system(config.system).m)
"""


@pytest.mark.slow
def test_an_algorithm_named_module_class_trains_evaluates_and_sweeps(tmp_path, monkeypatch):
    """From the shell, a user's algorithm is ``--algo module:Class``: a fresh interpreter imports
    it from the current directory to train, to evaluate the run, and in a sweep's workers."""
    import importlib.util
    import os
    import subprocess
    import sys
    from pathlib import Path

    import cac

    (tmp_path / "myalgo.py").write_text(MY_ALGO)
    src = str(Path(cac.__file__).parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((src, os.environ.get("PYTHONPATH", "")))}

    def cac_json(*argv):
        done = subprocess.run(
            [sys.executable, "-P", "-m", "cac.cli", *argv, "--json"],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    name = "myalgo:OpenLoop_"
    train = ["train", "--system", "car", "--algo", name, "--preset", "smoke"]
    summary = cac_json(*train, "--out", "r")
    assert summary["algo"] == name and summary["env_steps"] > 0
    assert cac_json("eval", "r")["mauc_mean"] == summary["mauc_mean"]
    sweep = ["sweep", "--systems", "car", "--algos", f"ppo,{name}", "--seeds", "1"]
    result = cac_json(*sweep, "--preset", "smoke", "--out", "s", "--workers", "2")
    assert result["done"] == 2
    run = tmp_path / "s" / "runs" / "car" / "myalgo.OpenLoop_" / "seed0"
    assert json.loads((run / "summary.json").read_text())["mauc_mean"] == summary["mauc_mean"]
    if importlib.util.find_spec("ray") is not None:
        # A local Ray cluster's workers are other interpreters too, started by Ray.
        sweep = ["sweep", "--systems", "car", "--algos", name, "--seeds", "1", "--preset", "smoke"]
        result = cac_json(*sweep, "--out", "ray", "--workers", "1", "--backend", "ray")
        assert result["done"] == 1
        run = tmp_path / "ray" / "runs" / "car" / "myalgo.OpenLoop_" / "seed0"
        assert json.loads((run / "summary.json").read_text())["mauc_mean"] == summary["mauc_mean"]

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="algorithm 'myalgo:nope': module 'myalgo' has no"):
        registry.algorithm_class("myalgo:nope")
    with pytest.raises(ValueError, match="'myalgo:ZeroPolicy' is not a subclass"):
        registry.algorithm_class("myalgo:ZeroPolicy")
    sys.modules.pop("myalgo", None)
