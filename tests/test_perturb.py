import pytest
import torch

from cac.eval.banks import make_bank
from cac.eval.controllers import OpenLoop
from cac.eval.harness import evaluate, rollout
from cac.eval.perturb import DisturbedSystem, Perturbation, parse_perturbation, perturb
from cac.systems import make_system


class Feedback:
    """A fixed linear feedback δu = −0.5·(v-like coordinates) so perturbations matter."""

    def __init__(self, system):
        self.system = system

    def __call__(self, obs):
        e = self.system.state_error(obs.x, obs.x_ref)
        return -0.5 * e[:, -self.system.m :]


def _bank(system):
    return make_bank(system, "test", references=3, errors=2)


def test_zero_perturbation_reproduces_the_nominal_mauc_exactly():
    pvtol = make_system("pvtol")
    bank = _bank(pvtol)
    nominal = evaluate(pvtol, Feedback(pvtol), bank).episodes["mauc"]
    for spec in ("disturbance=0", "noise=0,delay=0", "mass=1.0"):
        plant, controller = perturb(pvtol, Feedback(pvtol), parse_perturbation(spec))
        again = evaluate(plant, controller, bank).episodes["mauc"]
        assert again.tolist() == nominal.tolist(), spec


@pytest.mark.parametrize("kind", ["uniform", "sinusoid"])
def test_disturbance_bound_is_respected(kind):
    car = make_system("car")
    plant = DisturbedSystem(car, 0.3, kind, seed=0)
    x = torch.rand(64, 4) + torch.tensor([0, 0, 0, 1.0])
    u = torch.zeros(64, 2)
    diffs = torch.stack([plant.xdot(x, u) - car.xdot(x, u) for _ in range(100)])
    assert diffs.abs().max() <= 0.3 + 1e-6
    assert diffs.abs().max() > 0.25  # the bound is actually used
    torch.testing.assert_close(plant.f(x), car.f(x))


def test_disturbance_and_mismatch_change_the_outcome():
    pvtol = make_system("pvtol")
    bank = _bank(pvtol)
    nominal = evaluate(pvtol, Feedback(pvtol), bank).mauc_mean
    for spec in ("disturbance=0.5", "mass=1.3", "noise=0.2"):
        plant, controller = perturb(pvtol, Feedback(pvtol), parse_perturbation(spec))
        assert evaluate(plant, controller, bank).mauc_mean != nominal, spec


class _Ramp:
    """δu = 0.01·k at the k-th call, whatever the state: a delay shows as a shift of it."""

    def __init__(self):
        self.k = 0

    def __call__(self, obs):
        self.k += 1
        return torch.full((obs.x.shape[0], 2), 0.01 * self.k)


def test_delay_shifts_the_applied_control_by_k_steps():
    car = make_system("car")
    bank = _bank(car)

    base = rollout(car, _Ramp(), bank)
    plant, delayed = perturb(car, _Ramp(), Perturbation(delay=3))
    late = rollout(plant, delayed, bank)
    u_ref = bank.references.u[bank.ref_index, :10]
    torch.testing.assert_close(late.u[:, :3], torch.clamp(u_ref[:, :3], car.u_min, car.u_max))
    torch.testing.assert_close(late.u[:, 3:10] - u_ref[:, 3:10], base.u[:, :7] - u_ref[:, :7])


def test_command_delay_shifts_the_whole_command_by_k_steps():
    """The command sent k steps ago reaches the plant, feed-forward included; nothing (u = 0,
    within U) before the first one arrives."""
    car = make_system("car")
    bank = _bank(car)

    base = rollout(car, _Ramp(), bank)
    plant, delayed = perturb(car, _Ramp(), parse_perturbation("command_delay=3"))
    late = rollout(plant, delayed, bank)
    zero = torch.clamp(torch.zeros_like(late.u[:, :3]), car.u_min, car.u_max)
    torch.testing.assert_close(late.u[:, :3], zero)
    torch.testing.assert_close(late.u[:, 3:10], base.u[:, :7])
    with pytest.raises(ValueError, match="two models of one latency"):
        parse_perturbation("delay=1,command_delay=1")


def test_perturbation_errors_are_clear():
    car, pvtol = make_system("car"), make_system("pvtol")
    with pytest.raises(ValueError, match="pvtol has no constant c1; its constants are"):
        perturb(pvtol, OpenLoop(2), parse_perturbation("c1=1.1"))
    with pytest.raises(ValueError, match="car has no constant mass"):
        perturb(car, OpenLoop(2), parse_perturbation("mass=2"))
    with pytest.raises(ValueError, match="unknown disturbance kind"):
        parse_perturbation("disturbance=0.1,kind=gusts")
    with pytest.raises(ValueError, match="needs a number"):
        parse_perturbation("noise=lots")
    with pytest.raises(ValueError, match="key=value"):
        parse_perturbation("delay")
    with pytest.raises(ValueError, match="disturbance must be finite and >= 0"):
        Perturbation(disturbance=-1)
    for text, message in [
        ("disturbance=inf", "disturbance must be finite"),
        ("noise=nan", "noise must be finite"),
        ("mass=inf", "factor of mass must be positive and finite"),
        ("seed=-1", "perturbation seed must be an integer in"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_perturbation(text)


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("", ""),
        ("seed=4", ""),  # nothing random to seed: the nominal plant
        ("kind=sinusoid,delay=1", "delay=1"),  # the kind of no disturbance changes nothing
        ("delay=2, noise=0.05", "noise=0.05,delay=2"),
        ("noise=0.05,delay=2.0", "noise=0.05,delay=2"),
        ("command_delay=1.0,noise=0.05", "noise=0.05,command_delay=1"),
        (
            "mass=1.2,seed=3,disturbance=0.1,kind=sinusoid,inertia=0.9",
            "disturbance=0.1,kind=sinusoid,inertia=0.9,mass=1.2,seed=3",
        ),
    ],
)
def test_perturbation_spec_is_canonical_and_parses_back(text, spec):
    def effect(q: Perturbation):
        """What changes the plant: the kind only with a disturbance, the seed with randomness."""
        random = q.disturbance > 0 or q.noise > 0
        kind = q.kind if q.disturbance > 0 else None
        seed = q.seed if random else None
        return q.disturbance, kind, q.params, q.noise, q.delay, q.command_delay, seed

    p = parse_perturbation(text)
    assert p.spec() == spec
    again = parse_perturbation(spec)
    assert again.spec() == spec and effect(again) == effect(p)


def test_eval_perturb_and_robustness_commands(tmp_path, capsys):
    import json

    from cac.cli import main

    run = tmp_path / "run"
    argv = ["train", "--system", "car", "--algo", "ppo", "--preset", "smoke", "--out", str(run)]
    assert main([*argv, "--json"]) == 0
    nominal = json.loads(capsys.readouterr().out)["mauc_mean"]
    assert main(["eval", str(run), "--perturb", "disturbance=0.5,kind=sinusoid", "--json"]) == 0
    perturbed = json.loads(capsys.readouterr().out)
    assert perturbed["perturbation"]["kind"] == "sinusoid" and perturbed["mauc_mean"] != nominal
    out = tmp_path / "rob"
    rob = ["robustness", str(run), "--vary", "delay", "--levels", "0,2", "--out", str(out)]
    assert main([*rob, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["level"] for r in rows] == [0.0, 2.0] and rows[0]["mauc"] == nominal
    written = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert written == {"robustness.csv", "robustness.md", "robustness.png"}
    # A second study into the same --out replaces the first only with --force.
    assert main(rob) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "or pass --force" in err
    again = ["robustness", str(run), "--out", str(out), "--force"]
    assert main([*again, "--vary", "wind", "--levels", "1"]) == 2
    assert "--vary takes" in capsys.readouterr().err
    assert main([*again, "--vary", "delay", "--levels", "inf"]) == 2
    assert "--levels must be finite, got inf" in capsys.readouterr().err
    assert (out / "robustness.csv").is_file()
    # Every level is checked before the first is evaluated, and a repeated one is refused.
    fresh = ["--out", str(tmp_path / "rob2")]
    for levels, message in (
        ("0,1,-1", "delay levels are whole steps, got -1.0"),
        ("0,2,2", "--levels repeats 2"),
        ("a,b", "--levels takes numbers separated by commas, got 'a,b'"),
    ):
        assert main(["robustness", str(run), "--vary", "delay", "--levels", levels, *fresh]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "rob2").exists()


def test_real_robot_draws_follow_the_stated_distribution():
    from cac.experiments.sim2real import protocol_bank, real_robot

    draws = [real_robot(i) for i in range(50)]
    factors = [f for d in draws for f in d.params.values()]
    assert min(factors) >= 0.9 and max(factors) <= 1.1 and max(factors) - min(factors) > 0.1
    assert {d.command_delay for d in draws} == {0, 1} and {d.noise for d in draws} == {0.02}
    assert {d.delay for d in draws} == {0}
    assert real_robot(3) == real_robot(3)
    bank = protocol_bank()
    assert bank.episodes == 5 and bank.references.size == 1


def test_sim2real_command(tmp_path, capsys):
    import json

    import numpy as np
    import pandas as pd

    from cac.cli import main

    tb, tb1, tb_long, car = (tmp_path / name for name in ("tb", "tb1", "tb_long", "car"))
    for system, run, extra in (
        ("turtlebot", tb, []),
        ("turtlebot", tb1, ["--seed", "1"]),
        ("turtlebot", tb_long, ["--set", "total_steps=4000"]),
        ("car", car, []),
    ):
        argv = ["train", "--system", system, "--algo", "ppo", "--preset", "smoke", *extra]
        assert main([*argv, "--out", str(run), "--json"]) == 0
    capsys.readouterr()
    out = tmp_path / "s2r"
    runs = [str(tb), str(tb1), str(tb_long)]
    assert main(["sim2real", *runs, "--out", str(out), "--draws", "3", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)["table"]
    assert (out / "sim2real.png").is_file()
    # Another budget is its own row; the two seeds of one budget pool, with their intervals
    # over the seeds' means (n = 2) and over the robots' means (n = 3), not over all 6 values.
    drawn = pd.read_csv(out / "sim2real.csv").query("robot != 'nominal' and total_steps == 3000")

    def half(means):
        return 1.96 * np.std(means, ddof=1) / np.sqrt(len(means))

    over_seeds = half(drawn.groupby("run")["mauc"].mean().to_numpy())
    over_robots = half(drawn.groupby("robot")["mauc"].mean().to_numpy())
    row = "| ppo | smoke | 3,000 | 2 | "
    (line,) = [t for t in table.splitlines() if t.startswith(row)]
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert cells[5:] == [f"{drawn['mauc'].mean():.2f}", f"{over_seeds:.2f}", f"{over_robots:.2f}"]
    assert "| ppo | smoke | 4,000 | 1 | " in table and table.count("| ppo |") == 2
    assert main(["sim2real", str(car), "--out", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err  # the first study is kept
    assert main(["sim2real", str(car), "--out", str(out), "--force"]) == 2
    assert "the protocol is for the turtlebot" in capsys.readouterr().err


def _config_only_run(path, system="car", seed=0, preset="smoke", total_steps=3000):
    """A run directory holding only its config: enough for what runs before any evaluation."""
    import json

    from cac.algos.config import json_ready, to_dict
    from cac.algos.presets import preset_config

    path.mkdir(parents=True)
    config = preset_config("ppo", system, preset, seed, total_steps=total_steps)
    (path / "config.json").write_text(json.dumps(json_ready(to_dict(config))))
    return str(path)


def test_robustness_keeps_presets_and_budgets_apart(tmp_path, monkeypatch):
    from cac.experiments import robustness

    runs = [
        _config_only_run(tmp_path / "a", seed=0),
        _config_only_run(tmp_path / "b", seed=1),
        _config_only_run(tmp_path / "c", seed=0, preset="quick", total_steps=2_000_000),
    ]
    mauc = {runs[0]: 1.0, runs[1]: 3.0, runs[2]: 10.0}
    summary = {"mauc_ci95": 0.0, "terminated_fraction": 0.0}
    # The pooling is under test, not the evaluation: each run scores a fixed MAUC.
    monkeypatch.setattr(
        robustness,
        "evaluate_run",
        lambda run, bank, perturbation: {**summary, "mauc_mean": mauc[run]},
    )
    result = robustness.robustness_sweep(runs, "noise", [0.0], tmp_path / "out")
    assert "| car | ppo | smoke | 3,000 | 2 | 2.00 ± " in result["table"]
    assert "| car | ppo | quick | 2,000,000 | 1 | 10.00 |" in result["table"]
    assert {(r["preset"], r["total_steps"]) for r in result["rows"]} == {
        ("smoke", 3000),
        ("quick", 2_000_000),
    }


def test_robustness_refuses_a_run_counted_twice(tmp_path, capsys):
    from cac.cli import main

    car = _config_only_run(tmp_path / "car")
    copy = _config_only_run(tmp_path / "copy-of-car")
    rob = ["--vary", "noise", "--levels", "0", "--out", str(tmp_path / "rob")]
    for again in (car, f"{car}/"):
        assert main(["robustness", car, again, *rob]) == 2
        assert (
            f"{car} and {again} are the same run directory given twice" in capsys.readouterr().err
        )
    assert main(["robustness", car, copy, *rob]) == 2
    err = capsys.readouterr().err
    assert car in err and copy in err and "would count seed 0 twice" in err
    assert not (tmp_path / "rob").exists()


def test_sim2real_refuses_a_run_counted_twice(tmp_path, capsys):
    from cac.cli import main

    tb = _config_only_run(tmp_path / "tb", system="turtlebot")
    tb_copy = _config_only_run(tmp_path / "tb-copy", system="turtlebot")
    assert main(["sim2real", tb, tb_copy, "--out", str(tmp_path / "s2r")]) == 2
    err = capsys.readouterr().err
    assert tb in err and tb_copy in err and "would count seed 0 twice" in err


def test_the_readme_perturb_example_applies_to_the_system_it_names():
    import re
    from pathlib import Path

    from cac.systems import available_systems

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    (line,) = [x for x in readme.splitlines() if x.startswith("cac eval") and "--perturb" in x]
    spec = line.split("--perturb ")[1].split()[0]
    comment = line.partition("#")[2]
    named = [s for s in available_systems() if re.search(rf"\b{s}\b", comment, re.IGNORECASE)]
    assert len(named) == 1, f"the example should name the system of its run: {line}"
    system = make_system(named[0])
    perturbation = parse_perturbation(spec)
    plant, _ = perturb(system, OpenLoop(system.m), perturbation)
    for name, factor in perturbation.params.items():
        scaled = getattr(plant.params, name)
        assert scaled == pytest.approx(factor * getattr(system.params, name)), name
