import json
import subprocess
import sys

import pandas as pd
import pytest

from cac.cli import main


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def test_systems(capsys):
    assert main(["systems"]) == 0
    text = capsys.readouterr().out
    assert "quadrotor" in text and "10" in text
    assert main(["systems", "--json"]) == 0
    rows = _json(capsys)["systems"]
    assert (rows[0]["name"], rows[0]["n"], rows[0]["m"]) == ("car", 4, 2)


def test_systems_lists_the_physical_constants(capsys):
    from cac.systems import make_system

    assert main(["systems", "--json"]) == 0
    rows = {r["name"]: r for r in _json(capsys)["systems"]}
    assert rows["car"]["constants"] == {}
    assert rows["pvtol"]["constants"]["mass"] == make_system("pvtol").params.mass
    assert rows["turtlebot"]["constants"] == {"c1": 0.9061, "c2": 0.8831, "c3": 0.8548}
    assert {"n", "m", "dt", "horizon_s", "steps", "state", "control"} <= set(rows["car"])
    assert main(["systems"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert "mass=0.486" in lines["pvtol"] and lines["car"].endswith("none")


def test_simulate_writes_tables_plot_and_json(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["simulate", "--system", "car", "--controller", "open-loop", "--out", str(out)]
    assert main([*args, "--json"]) == 0
    summary = _json(capsys)
    assert summary["mauc_mean"] > 0 and summary["mauc_ci95"] > 0
    assert summary["episodes"] == 1000 and summary["inference_ms"] > 0
    episodes = pd.read_csv(out / "episodes.csv")
    assert len(episodes) == 1000
    assert episodes["mauc"].mean() == pytest.approx(summary["mauc_mean"])
    assert (out / "steps.csv").stat().st_size > 0
    assert (out / "tracking.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "summary.json").read_text()) == summary
    # A second simulation into the same directory asks first.
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "is not empty (curve.csv, episodes.csv," in err and "pass --force" in err
    assert json.loads((out / "summary.json").read_text()) == summary
    assert main([*args, "--force"]) == 0
    assert "MAUC" in capsys.readouterr().out


def test_simulate_never_writes_into_a_run(tmp_path, capsys):
    from cac.algos.config import to_dict
    from cac.algos.presets import preset_config

    run = tmp_path / "run"
    run.mkdir()
    config = json.dumps(to_dict(preset_config("ppo", "car", "smoke")))
    (run / "config.json").write_text(config)
    (run / "summary.json").write_text('{"mauc_mean": 1.0}')
    for out in (run, run / "test"):
        args = ["simulate", "--system", "car", "--out", str(out), "--force"]
        assert main(args) == 2
        assert f"the training run {run}" in capsys.readouterr().err
    assert (run / "summary.json").read_text() == '{"mauc_mean": 1.0}'
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "summary.json"]


def test_bench_sim_json(capsys):
    assert main(["bench-sim", "--system", "pvtol", "--envs", "64", "--steps", "5", "--json"]) == 0
    result = _json(capsys)
    assert result["env_steps_per_s"] > 0 and result["num_envs"] == 64


def test_bad_input_gives_one_line_errors(tmp_path, capsys):
    assert main(["simulate", "--system", "boat", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown system 'boat'" in err
    with pytest.raises(SystemExit):
        main(["bench-sim", "--system", "car", "--seed", "-3"])
    assert "seed must be an integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench-sim", "--system", "car", "--envs", "0"])


def test_console_script_runs():
    done = subprocess.run(
        [sys.executable, "-m", "cac.cli", "systems", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(done.stdout)["systems"][4]["name"] == "turtlebot"


def test_fit_dynamics_json(tmp_path, capsys):
    out = tmp_path / "dyn"
    argv = [
        "fit-dynamics",
        "--system",
        "turtlebot",
        "--out",
        str(out),
        "--steps",
        "3",
        "--transitions",
        "500",
        "--json",
    ]
    assert main(argv) == 0
    m = _json(capsys)
    assert m["heldout_mse"] >= 0 and m["heldout_rel_error"] >= 0 and m["uniform_mse"] >= 0
    files = {"config.json", "model.pt", "metrics.json"}
    assert {p.name for p in out.iterdir()} - {".lock"} == files
    # A second fit into the same directory, or one into a run directory, asks first.
    model = (out / "model.pt").read_bytes()
    assert main(argv) == 2
    assert "is not empty (config.json, metrics.json, model.pt)" in capsys.readouterr().err
    assert (out / "model.pt").read_bytes() == model
    assert main([*argv, "--seed", "1", "--force"]) == 0
    assert (out / "model.pt").read_bytes() != model
    # A training run's directory is refused even with --force.
    from cac.algos.config import to_dict
    from cac.algos.presets import preset_config

    run = tmp_path / "run"
    run.mkdir()
    config = json.dumps(to_dict(preset_config("cac", "turtlebot", "smoke")))
    (run / "config.json").write_text(config)
    assert main([*argv[:4], str(run), *argv[5:], "--force"]) == 2
    assert f"holds the training run {run}" in capsys.readouterr().err
    assert (run / "config.json").read_text() == config
    # So is the model folder of one: the run would resume with a model it was not trained on.
    assert main([*argv[:4], str(run / "dynamics"), *argv[5:], "--force"]) == 2
    assert f"is inside the training run {run}" in capsys.readouterr().err
    assert not (run / "dynamics" / "model.pt").exists()


def test_certify_report_with_and_without_policy(tmp_path, capsys):
    from cac.certificates.metric import MetricGenerator, save_metric
    from cac.models.policy import GaussianPolicy, PolicyConfig, save_policy
    from cac.systems import make_system

    dyn = tmp_path / "dyn"
    fit = ["fit-dynamics", "--system", "car", "--out", str(dyn), "--steps", "3"]
    assert main([*fit, "--transitions", "500", "--json"]) == 0
    capsys.readouterr()
    save_metric(tmp_path / "metric.pt", MetricGenerator.for_system(make_system("car")))
    save_policy(tmp_path / "policy.pt", GaussianPolicy(PolicyConfig("car")))
    base = ["certify", "--dynamics", str(dyn), "--metric", str(tmp_path / "metric.pt")]
    assert main([*base, "--samples", "64", "--json", "--out", str(tmp_path / "c.json")]) == 0
    report = _json(capsys)
    assert report == json.loads((tmp_path / "c.json").read_text())
    assert report["controller"].startswith("open loop")
    again = [*base, "--samples", "64", "--json", "--out", str(tmp_path / "c.json")]
    assert main(again) == 2
    assert "c.json exists; choose another --out, or pass --force" in capsys.readouterr().err
    assert main([*again, "--force"]) == 0 and _json(capsys) == report
    assert main([*base, "--force"]) == 2
    assert "--force lets --save-metric or --out replace a file" in capsys.readouterr().err
    for states in ("uniform", "trajectory"):
        for model in ("learned", "true"):
            s = report[states][model]
            assert s["states"] == 64 and 0 <= s["C_M_negative_fraction"] <= 1
            assert s["C_W1_max_eig"]["median"] <= s["C_W1_max_eig"]["p95"]
    policy = ["--policy", str(tmp_path / "policy.pt"), "--samples", "32", "--episodes", "4"]
    assert main([*base, *policy]) == 0
    text = capsys.readouterr().out
    assert "controller: policy mean" in text
    assert "4 whole test-bank episodes, true model, euclidean: realised rate" in text

    save_metric(tmp_path / "pvtol.pt", MetricGenerator.for_system(make_system("pvtol")))
    assert main(["certify", "--dynamics", str(dyn), "--metric", str(tmp_path / "pvtol.pt")]) == 2
    assert "the dynamics are for car, the metric for pvtol" in capsys.readouterr().err


def _subparsers(parser):
    """Every (command, parser) under ``parser``, its own included."""
    import argparse

    found = [("cac", parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += [(f"cac {name}", sub)]
    return found


def test_every_option_of_every_command_has_help():
    import argparse

    from cac.cli import build_parser

    parser = build_parser()
    missing = []
    for command, p in _subparsers(parser):
        for action in p._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if isinstance(action, argparse._SubParsersAction):
                helped = {a.dest for a in action._choices_actions if a.help}
                missing += [f"cac {name}" for name in action.choices if name not in helped]
                continue
            if not action.help or action.help == argparse.SUPPRESS:
                missing.append(f"{command} {'/'.join(action.option_strings) or action.dest}")
        p.format_help()  # every help text formats (a stray % would raise here)
    assert not missing, f"options without help: {missing}"


def test_open_ended_options_list_their_choices():
    from cac.algos.methods import METHODS
    from cac.cli import build_parser
    from cac.systems import available_systems

    for command, p in _subparsers(build_parser()):
        for action in p._actions:
            if {"--system", "--systems"} & set(action.option_strings):
                assert "module:Class" in action.help, command
                assert all(name in action.help for name in available_systems()), command
            if "--algos" in action.option_strings:
                assert all(name in action.help for name in METHODS)


def test_help_shows_examples_presets_and_every_algorithm(capsys):
    from cac.algos.registry import algorithm_names

    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    examples = [line for line in text.splitlines() if line.startswith("  cac ")]
    assert 5 <= len(examples) <= 8 and any("cac config" in line for line in examples)
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    assert "train PPO or CAC" not in text and "any registered algorithm" in text
    assert all(name in text for name in algorithm_names())
    for preset in ("smoke:", "quick:", "paper:"):
        assert preset in text
    assert "15M steps" in text and "``" not in text


def test_every_config_field_is_described():
    from cac.algos.config import TrainConfig, describe_config, to_dict

    def leaves(data, prefix=""):
        for key, value in data.items():
            if isinstance(value, dict):
                yield from leaves(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}"

    fields = describe_config(TrainConfig())
    assert [f.key for f in fields] == list(leaves(to_dict(TrainConfig())))
    undocumented = [f.key for f in fields if not f.description.strip()]
    assert not undocumented, f"config fields without a docstring: {undocumented}"
    by_key = {f.key: f for f in fields}
    assert by_key["ppo.num_envs"].description == "Environments stepped together (N)."
    assert by_key["ppo.actor_hidden"].type == "tuple[int, ...]"
    assert by_key["cac.ccm.pd_form"].type == "random|eigen|max|c3m"
    assert by_key["algo"].description == "A registered algorithm (cac.algos.registry)."


def test_field_docs_reads_the_string_under_each_field():
    from dataclasses import dataclass

    from cac.algos.config import field_docs

    @dataclass
    class Toy:
        a: int = 1
        """First
        field, ``a``."""
        b: float = 2.0
        c: str = "x"
        """Third."""

    assert field_docs(Toy) == {"a": "First field, a.", "c": "Third."}


def test_config_prints_and_round_trips_the_resolved_config(capsys):
    from cac.algos.config import TrainConfig, from_dict
    from cac.algos.presets import NAMED, preset_config

    base = ["config", "--system", "pvtol", "--algo", "ppo", "--preset", "smoke", "--seed", "3"]
    assert main([*base, "--set", "ppo.gamma=0.9", "--json"]) == 0
    data = _json(capsys)
    expected = preset_config("ppo", "pvtol", "smoke", 3, **{"ppo.gamma": 0.9})
    assert from_dict(TrainConfig, data["config"]) == expected
    fields = {f["key"]: f for f in data["fields"]}
    assert fields["ppo.gamma"]["value"] == 0.9 and fields["total_steps"]["value"] == 3000
    assert fields["seed"]["value"] == 3 and fields["ppo.gamma"]["type"] == "float"

    # Every printed value, given back through --set, resolves to the same config.
    pairs = [f"{k}={json.dumps(f['value'])}" for k, f in fields.items() if k not in NAMED]
    again = [*base, "--json"] + [arg for pair in pairs for arg in ("--set", pair)]
    assert main(again) == 0
    assert _json(capsys)["config"] == data["config"]

    assert main(base) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# pvtol / ppo, preset smoke, seed 3")
    row = next(line for line in lines if line.startswith("ppo.num_envs "))
    assert row.split()[1:3] == ["16", "int"] and row.endswith("Environments stepped together (N).")
    assert len(lines) == 1 + len(fields)

    assert main(["config", "--set", "ppo.bogus=1"]) == 2
    assert "unknown config field ppo.bogus" in capsys.readouterr().err
