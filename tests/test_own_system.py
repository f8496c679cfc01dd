"""A user's own robot: the README's one-file system through every command, and the checks that
refuse a malformed one."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import cac
from cac.cli import main
from cac.systems import ControlAffineSystem, SystemSpec, make_system, register_system, registry

README = Path(__file__).resolve().parents[1] / "README.md"
NAME = "myrobot:MyRobot"


def readme_robot() -> str:
    """The Python block of the README's "Your own robot in one file" section."""
    section = README.read_text().split("## Your own robot in one file", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "the README's own-robot section has no Python block"
    return match.group(1)


@pytest.fixture
def registry_copy(monkeypatch):
    """Registrations made by a test are forgotten after it."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))


@pytest.fixture
def own_robot(tmp_path, monkeypatch, registry_copy):
    """The README's ``myrobot.py`` in a fresh current directory that is not on sys.path."""
    (tmp_path / "myrobot.py").write_text(readme_robot())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd())])
    yield tmp_path
    sys.modules.pop("myrobot", None)


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_module_class_name_imports_checks_and_registers(own_robot):
    robot = make_system(NAME)
    assert (robot.name, robot.n, robot.m, robot.dt, robot.spec.steps) == (
        "myrobot",
        4,
        2,
        0.05,
        100,
    )
    assert make_system("myrobot").params.mass == 0.5  # registered under its SPEC.name
    assert make_system(NAME, mass=1.0).params.mass == 1.0
    # The current directory was searched last: appended, so it never shadows an installed module.
    assert sys.path[-1] == str(own_robot)
    x = torch.tensor([[0.0, 0.0, 1.0, -2.0]], dtype=torch.float64)
    torch.testing.assert_close(robot.f(x), torch.tensor([[1.0, -2.0, -0.4, 0.8]]).double())
    u = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(robot.xdot(x, u)[0, 2], torch.tensor(1.0 - 0.4).double())


@pytest.mark.slow
def test_train_eval_certify_export_from_the_cli(own_robot, capsys):
    """The README's commands, on the README's file: train (smoke), eval, certify, export."""
    run = own_robot / "runs" / "myrobot"
    argv = ["train", "--system", NAME, "--preset", "smoke", "--out", str(run), "--json"]
    assert main(argv) == 0
    summary = _json(capsys)
    assert summary["system"] == NAME and summary["algo"] == "cac" and summary["mauc_mean"] > 0
    assert summary["env_steps"] <= 3_000  # the smoke preset's budget
    assert json.loads((run / "config.json").read_text())["system"] == NAME

    # A fresh interpreter, like the console script: no current directory on sys.path (-P).
    src = str(Path(cac.__file__).parents[1])  # the package under test, not the robot's module
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((src, os.environ.get("PYTHONPATH", "")))}
    done = subprocess.run(
        [sys.executable, "-P", "-m", "cac.cli", "eval", str(run), "--json"],
        capture_output=True,
        text=True,
        env=env,
        cwd=own_robot,
    )
    assert done.returncode == 0, done.stderr
    evaluated = json.loads(done.stdout)
    assert evaluated["mauc_mean"] == pytest.approx(summary["mauc_mean"])

    argv = ["certify", "--dynamics", str(run / "dynamics"), "--metric", str(run / "metric.pt")]
    assert main([*argv, "--policy", str(run / "policy.pt"), "--samples", "64", "--json"]) == 0
    report = _json(capsys)
    assert report["system"] == "myrobot" and report["controller"].startswith("policy")
    assert report["trajectory"]["true"]["states"] == 64

    pytest.importorskip("onnxscript")
    pytest.importorskip("onnx")
    model = own_robot / "myrobot.onnx"
    assert main(["export", str(run), "--out", str(model), "--json"]) == 0
    metadata = _json(capsys)
    assert metadata["system"] == "myrobot" and model.is_file()
    assert [s["unit"] for s in metadata["state"]] == ["m", "m", "m/s", "m/s"]
    assert [c["unit"] for c in metadata["control"]] == ["N", "N"]


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--out", "sim", "--json"],
        ["bench-sim", "--envs", "8", "--steps", "3", "--json"],
        ["fit-dynamics", "--out", "dyn", "--steps", "2", "--transitions", "200", "--json"],
    ],
    ids=lambda argv: argv[0],
)
def test_every_system_command_takes_module_class(own_robot, capsys, argv):
    assert main([argv[0], "--system", NAME, *argv[1:]]) == 0
    assert _json(capsys)["system"] == "myrobot"


@pytest.mark.slow
def test_sweep_runs_a_module_class_job_in_a_worker(own_robot, capsys):
    """A spawned worker imports the module again, from the sweep's current directory."""
    argv = ["sweep", "--systems", NAME, "--algos", "lqr", "--seeds", "1", "--preset", "smoke"]
    assert main([*argv, "--out", "sweep", "--workers", "1", "--json"]) == 0
    assert _json(capsys)["done"] == 1
    run = own_robot / "sweep" / "runs" / "myrobot" / "lqr" / "seed0"
    assert json.loads((run / "config.json").read_text())["system"] == NAME
    assert (run / "summary.json").is_file()


@pytest.mark.slow
def test_a_worker_that_dies_fails_its_jobs_and_the_sweep_goes_on(own_robot, capsys):
    """A worker killed under a job (here it exits when the job first evaluates its system, as
    an out-of-memory kill would end it) breaks the pool, which ends the other worker too: the
    job whose own worker died twice is recorded as failed, and the other job, ended with it,
    runs again and finishes."""
    (own_robot / "dying.py").write_text(
        readme_robot()
        + """
import dataclasses, multiprocessing, os


class Dying(MyRobot):
    SPEC = dataclasses.replace(MyRobot.SPEC, name="dying")

    def f(self, x):
        if multiprocessing.parent_process() is not None:  # in a sweep's worker only
            os._exit(9)
        return super().f(x)
"""
    )
    argv = ["sweep", "--systems", "dying:Dying,car", "--algos", "lqr", "--seeds", "1"]
    try:
        assert main([*argv, "--preset", "smoke", "--out", "sweep", "--workers", "2", "--json"]) == 1
    finally:
        sys.modules.pop("dying", None)
    assert _json(capsys)["failed"] == 1
    records = json.loads((own_robot / "sweep" / "sweep.json").read_text())["results"]
    status = {r["system"]: (r["status"], r.get("error", "")) for r in records}
    # The car job finishes: in the first pool if its result came back before the pool broke,
    # else in a later one (then as "skipped" where it had finished but its result was lost).
    assert status["car"][0] in ("done", "resumed", "skipped")
    assert (own_robot / "sweep" / "runs" / "car" / "lqr" / "seed0" / "summary.json").is_file()
    assert status["dying:Dying"][0] == "failed"
    assert "worker process training it died" in status["dying:Dying"][1]


def test_presets_give_a_system_of_yours_the_car_budgets(own_robot):
    from cac.algos.presets import preset_config

    for preset in ("quick", "paper"):
        mine = preset_config("ppo", NAME, preset)
        assert mine.total_steps == preset_config("ppo", "car", preset).total_steps
        assert mine.system == NAME
    assert preset_config("ppo", "segway", "quick").total_steps == 2_000_000


def test_units_come_from_the_table_or_the_spec():
    from cac.deploy.units import units_of

    assert units_of(make_system("car")) == (("m", "m", "rad", "m/s"), ("rad/s", "m/s^2"))
    assert units_of(make_system("cartpole"))[1] == ("N",)
    assert units_of(make_system("segway")) == (("m", "rad", "m/s", "rad/s"), ("",))


def test_naming_errors_are_one_line(own_robot, capsys):
    for name, message in [
        ("nosuchmodule:Robot", "cannot import 'nosuchmodule'"),
        ("myrobot:Nope", "module 'myrobot' has no 'Nope'"),
        ("myrobot:PuckParams", "is not a subclass of cac.systems.ControlAffineSystem"),
        ("myrobot:", "name a class as module:Class"),
        ("boat", "or name your own class as module:Class"),
    ]:
        assert main(["train", "--system", name, "--preset", "smoke", "--out", "r"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and message in err, err


def _spec(**changes):
    fields = {
        "name": "toy",
        "state_names": ("p", "v"),
        "control_names": ("a",),
        "x_bounds": ((-1.0, -1.0), (1.0, 1.0)),
        "u_bounds": ((-1.0,), (1.0,)),
        "x0_bounds": ((0.0, 0.0), (0.0, 0.0)),
        "xe_bounds": ((-0.1, -0.1), (0.1, 0.1)),
        "dt": 0.1,
        "horizon": 1.0,
        "position_idx": (0,),
        "u_base": (0.0,),
        "ref_scale": (0.0,),
        "ref_column": (0,),
    }
    return SystemSpec(**{**fields, **changes})


def _toy(f=None, B=None, **spec_changes):
    """A double integrator ṗ = v, v̇ = a whose f, B or spec a test replaces."""

    def good_f(self, x):
        return torch.stack((x[:, 1], torch.zeros_like(x[:, 1])), dim=-1)

    def good_B(self, x):
        return torch.tensor([[0.0], [1.0]]).to(x).expand(x.shape[0], -1, -1)

    return type(
        "Toy",
        (ControlAffineSystem,),
        {"SPEC": _spec(**spec_changes), "f": f or good_f, "B": B or good_B},
    )


def test_a_well_formed_class_registers_and_returns_itself(registry_copy):
    cls = _toy()
    assert register_system(cls) is cls and register_system(cls) is cls  # idempotent
    assert isinstance(make_system("toy"), cls)
    assert make_system("toy").params == ControlAffineSystem.Params()  # no constants by default


@pytest.mark.parametrize(
    ("cls", "message"),
    [
        (type("NoSpec", (ControlAffineSystem,), {}), "SPEC must be a cac.systems.SystemSpec"),
        (int, "is not a subclass of cac.systems.ControlAffineSystem"),
        (_toy(name="My-Robot"), "SPEC.name 'My-Robot' must be lower-case letters and digits"),
        (_toy(name="car"), "the system name 'car' is taken by cac.systems.car:Car"),
        (
            _toy(f=lambda self, x: x[:, :1]),
            r"f\(x\) must return \(2, 2\) for x: \(2, 2\), got \(2, 1\)",
        ),
        (
            _toy(B=lambda self, x: torch.tensor([[0.0], [1.0]]).to(x)),
            r"B\(x\) must return \(2, 2, 1\) for x: \(2, 2\), got \(2, 1\)",
        ),
        (_toy(f=lambda self, x: x.double()), r"f\(x\) must keep the dtype of x \(torch.float32\)"),
        (_toy(f=lambda self, x: x[:1].expand_as(x)), r"f\(x\) is not batched"),
        (_toy(f=lambda self, x: x / 0), r"f\(x\) is not finite on states of X"),
        (_toy(f=lambda self, x: x[:, 5]), r"f\(x\) fails on a torch.float32 batch x: \(2, 2\)"),
    ],
    ids=lambda v: v if isinstance(v, str) else getattr(v, "__name__", "cls"),
)
def test_a_malformed_class_is_refused_with_its_fault(registry_copy, cls, message):
    with pytest.raises(ValueError, match=message):
        register_system(cls)
    assert "toy" not in registry._REGISTRY


def test_a_spec_whose_references_start_outside_X_is_refused():
    with pytest.raises(ValueError, match="toy: x0_bounds must lie inside x_bounds"):
        _spec(x0_bounds=((0.0, 0.0), (2.0, 0.0)))
    with pytest.raises(ValueError, match="toy: control_units must be empty or have 1 entries"):
        _spec(control_units=("N", "N"))


def test_a_wrapped_angle_must_span_a_turn():
    """The step wraps to [0, 2π) and then clips to X: θ bounds of [−π, π] would clip θ = −0.15
    (reached from −0.05 at ω = −1) to π, so they are refused."""
    turn = ((-1.0, 0.0), (1.0, 2 * math.pi))
    assert _spec(x_bounds=turn, wrapped_idx=(1,)).wrapped_idx == (1,)
    half = ((-1.0, -math.pi), (1.0, math.pi))
    with pytest.raises(ValueError, match=r"toy: the wrapped angle v must have x_bounds \[0, 2π\]"):
        _spec(x_bounds=half, x0_bounds=((0.0, 0.0), (0.0, 0.0)), wrapped_idx=(1,))


def test_segway_and_cartpole_are_registered_like_a_user_system():
    """Shipped through the same API: their module:Class names are the same classes."""
    for name, path in (
        ("segway", "cac.systems.segway:Segway"),
        ("cartpole", "cac.systems.cartpole:CartPole"),
    ):
        assert type(make_system(path)) is type(make_system(name))
    assert make_system("cartpole", pole_mass=2.0).params.pole_mass == 2.0
    assert math.isclose(make_system("segway").spec.horizon, 6.0)


def test_cac_systems_lists_segway_and_cartpole(capsys):
    assert main(["systems", "--json"]) == 0
    rows = {r["name"]: r for r in _json(capsys)["systems"]}
    assert (rows["segway"]["n"], rows["segway"]["m"], rows["segway"]["steps"]) == (4, 1, 200)
    assert rows["segway"]["constants"] == {}
    assert rows["cartpole"]["constants"] == {
        "cart_mass": 1.0,
        "pole_mass": 1.0,
        "length": 1.0,
        "gravity": 9.81,
    }
