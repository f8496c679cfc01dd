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
    assert main(args) == 0
    assert "MAUC" in capsys.readouterr().out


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
    assert {p.name for p in out.iterdir()} == {"config.json", "model.pt", "metrics.json"}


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
    for states in ("uniform", "trajectory"):
        for model in ("learned", "true"):
            s = report[states][model]
            assert s["states"] == 64 and 0 <= s["C_M_negative_fraction"] <= 1
            assert s["C_W1_max_eig"]["median"] <= s["C_W1_max_eig"]["p95"]
    assert main([*base, "--policy", str(tmp_path / "policy.pt"), "--samples", "32"]) == 0
    assert "controller: policy mean" in capsys.readouterr().out

    save_metric(tmp_path / "pvtol.pt", MetricGenerator.for_system(make_system("pvtol")))
    assert main(["certify", "--dynamics", str(dyn), "--metric", str(tmp_path / "pvtol.pt")]) == 2
    assert "the dynamics are for car, the metric for pvtol" in capsys.readouterr().err
