import copy
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cac.algos.config import json_ready, to_dict
from cac.algos.methods import method_of
from cac.algos.presets import preset_config
from cac.cli import main
from cac.eval.harness import CURVE_TABLE, TRAJECTORY_TABLE, error_curve
from cac.experiments.report import (
    bootstrap_ci,
    build_report,
    interquartile_mean,
    table1,
)
from cac.experiments.sweep import Job, SweepProgress, plan, reuse_finished, run_sweep
from cac.runs import find_runs
from tests.procs import alive, children_of

GAE = "ppo.gae_lambda"


def _tiny(tmp_path):
    return plan(["car", "turtlebot"], ["ppo", "lqr"], range(2), "smoke", tmp_path / "sweep")


@pytest.mark.slow
def test_tiny_sweep_report_and_resume(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--systems", "car,turtlebot", "--algos", "ppo,lqr", "--seeds", "2"]
    argv += ["--preset", "smoke", "--out", str(out), "--workers", "2", "--json"]
    assert main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["done"] == 8 and first["failed"] == 0
    assert len(json.loads((out / "sweep.json").read_text())["results"]) == 8

    # An interrupted sweep: one run lost its summary, another never started.
    (out / "runs" / "car" / "ppo" / "seed1" / "summary.json").unlink()
    import shutil

    shutil.rmtree(out / "runs" / "turtlebot" / "lqr" / "seed0")
    assert main(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["skipped"] == 6 and again["resumed"] == 1 and again["done"] == 1

    report = tmp_path / "report"
    assert main(["report", str(out), "--out", str(report), "--json"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["runs"] == 8 and not built["unfinished"]
    names = {p.name for p in report.iterdir()}
    assert {"table1.md", "table1.csv", "table1.tex", "README.md"} <= names
    assert {"figure2_tracking_error.png", "figure2_tracking_error.pdf"} <= names
    assert {"figure6_trajectories.png", "figure6_trajectories.pdf"} <= names
    table = pd.read_csv(report / "table1.csv")
    assert set(table["method"]) == {"ppo", "lqr"} and set(table["seeds"]) == {2}


def test_failing_job_is_reported_and_the_others_finish(tmp_path):
    good = Job("car", "lqr", 0, "smoke", str(tmp_path / "good"))
    bad = Job("car", "ppo", 0, "smoke", str(tmp_path / "bad"), {"ppo.num_envs": 0})
    results = run_sweep([bad, good], tmp_path, workers=2, progress=False)
    status = {r["out"]: r for r in results}
    assert status[bad.out]["status"] == "failed"
    assert "ppo.num_envs must be at least 1" in status[bad.out]["error"]
    assert status[good.out]["status"] == "done"
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["status"] for r in saved["results"]] == ["failed", "done"]


def test_sweep_progress_bar_counts_env_steps_and_prints_job_lines(tmp_path):
    import io

    jobs = plan(["car"], ["ppo", "lqr"], range(2), "smoke", tmp_path)
    finished = Path(jobs[3].out)
    finished.mkdir(parents=True)
    (finished / "summary.json").write_text(json.dumps({"mauc_mean": 2.0}))
    stream = io.StringIO()
    board = SweepProgress(jobs, "sweep", file=stream)
    budgets = [job.config().total_steps for job in jobs]
    assert board.bar.total == sum(budgets) == 4 * 3000
    assert board.bar.n == budgets[3]  # a run finished before the sweep counts from the start

    ppo0, ppo1, lqr0, lqr1 = (job.out for job in jobs)
    board.advance(ppo0, 0)
    board.advance(ppo0, 256)
    board.advance(ppo0, 512)
    board.advance(lqr0, 0)
    assert board.bar.n == budgets[3] + 512
    board.finish({"out": ppo0, "status": "done", "summary": {"mauc_mean": 1.25}, "seconds": 7})
    board.advance(ppo0, 768)  # a report that arrives after the job's result changes nothing
    assert board.bar.n == budgets[3] + 3000
    board.finish({"out": ppo1, "status": "failed", "error": "ValueError: boom", "seconds": 1})
    board.finish({"out": lqr0, "status": "resumed", "summary": {"mauc_mean": 3.5}, "seconds": 2})
    board.finish({"out": lqr1, "status": "skipped", "summary": {"mauc_mean": 2.0}})
    assert board.bar.n == board.bar.total
    board.close()
    text = stream.getvalue()
    assert text.count("start   car / ppo / seed 0") == 1 and "start   car / lqr / seed 0" in text
    assert "done    car / ppo / seed 0: MAUC 1.250 (7 s)" in text
    assert "failed  car / ppo / seed 1: ValueError: boom" in text
    assert "resumed car / lqr / seed 0: MAUC 3.500 (2 s)" in text
    assert "skipped car / lqr / seed 1: MAUC 2.000 (finished before)" in text
    assert "12.0k/12.0k" in text and "failed=1" in text


def test_local_workers_report_env_steps_after_every_update(tmp_path, capsys, monkeypatch):
    reports = []
    advance = SweepProgress.advance

    def record(self, out, env_steps):
        reports.append((Path(out).name, env_steps))
        advance(self, out, env_steps)

    monkeypatch.setattr(SweepProgress, "advance", record)
    good = Job("car", "ppo", 0, "smoke", str(tmp_path / "good"))
    bad = Job("car", "ppo", 0, "smoke", str(tmp_path / "bad"), {"ppo.num_envs": 0})
    results = run_sweep([good, bad], tmp_path, workers=2, progress=True)
    assert {r["status"] for r in results} == {"done", "failed"}
    # 0 as it starts, then after each of the 11 updates of 256 steps that fit in 3000.
    config = good.config()
    steps = [n for name, n in reports if name == "good"]
    assert steps == list(range(0, config.total_steps, config.steps_per_update))
    err = capsys.readouterr().err
    assert "start   car / ppo / seed 0" in err and "done    car / ppo / seed 0: MAUC" in err
    assert "failed  car / ppo / seed 0: ValueError: ppo.num_envs must be at least 1" in err
    assert "3.00k/3.00k" in err


@pytest.mark.slow
def test_ray_backend_runs_the_tiny_sweep(tmp_path):
    ray = pytest.importorskip("ray")
    jobs = _tiny(tmp_path)[:4]
    results = run_sweep(jobs, tmp_path / "sweep", backend="ray", workers=2, progress=False)
    assert [r["status"] for r in results] == ["done"] * 4
    assert not ray.is_initialized()


def test_plan_rejects_unknown_names(tmp_path):
    with pytest.raises(ValueError, match="unknown method 'sac'"):
        plan(["car"], ["sac"], range(1), "smoke", tmp_path)
    with pytest.raises(ValueError, match="unknown system 'boat'"):
        plan(["boat"], ["ppo"], range(1), "smoke", tmp_path)
    jobs = plan(["car"], ["cac-no-entropy"], range(3), "quick", tmp_path)
    assert [j.seed for j in jobs] == [0, 1, 2]
    assert jobs[0].out.endswith("runs/car/cac-no-entropy/seed0")


def test_identity_penalty_method_needs_a_preset_with_a_penalty(tmp_path):
    """The Car's quick preset has a certificate penalty, so its M = I ablation is a method
    (named back from its config); the TurtleBot's has none, and the method is refused."""
    (job,) = plan(["car"], ["cac-identity-penalty"], range(1), "quick", tmp_path)
    config = job.config()
    assert config.cac.actor_certificate > 0 and config.cac.actor_certificate_metric == "identity"
    assert method_of(config) == "cac-identity-penalty"
    with pytest.raises(ValueError, match="'identity' changes nothing without a penalty"):
        plan(["turtlebot"], ["cac-identity-penalty"], range(1), "quick", tmp_path)


def _fake_run(
    root,
    method,
    system,
    seed,
    mauc,
    ms,
    entropy=True,
    preset="quick",
    total_steps=1000,
    name=None,
    **overrides,
):
    """A finished run of ``preset`` (plus dotted ``overrides``) as a training run writes it."""
    run = root / (name or f"{system}-{method}-{seed}")
    (run / "test").mkdir(parents=True)
    algo = "cac" if method.startswith("cac") else method
    settings = {"total_steps": total_steps, "cac.cmg_entropy": entropy, **overrides}
    config = to_dict(preset_config(algo, system, preset, seed, **settings))
    (run / "config.json").write_text(json.dumps(json_ready(config)))
    summary = {"mauc_mean": mauc, "inference_ms": ms, "env_steps": 1000}
    (run / "summary.json").write_text(json.dumps(summary))
    episodes = pd.DataFrame({"episode": [0], "reference": [0], "initial_error": [0]})
    episodes.to_csv(run / "test" / "episodes.csv", index=False)
    steps = pd.DataFrame(
        {
            "episode": [0, 0, 0],
            "step": [0, 1, 2],
            "time": [0.0, 0.1, 0.2],
            "norm_error": [1.0, 0.5 * mauc, 0.25],
            "x_p_x": [0.0, 1.0, 2.0],
            "xref_p_x": [0.0, 1.0, 2.0],
            "x_p_y": [0.1, 0.1, 0.0],
            "xref_p_y": [0.0, 0.0, 0.0],
        }
    )
    steps.to_csv(run / "test" / "steps.csv", index=False)
    error_curve(steps).to_csv(run / "test" / CURVE_TABLE, index=False)
    steps.to_csv(run / "test" / TRAJECTORY_TABLE, index=False)


def test_report_numbers_equal_a_hand_computation(tmp_path):
    maucs = [1.0, 2.0, 3.0, 10.0]
    for seed, value in enumerate(maucs):
        _fake_run(tmp_path / "runs", "cac", "car", seed, value, 0.05 + seed * 0.01)
        _fake_run(tmp_path / "runs", "cac-no-entropy", "car", seed, value + 1, 0.07, False)
    runs, unfinished = find_runs(tmp_path / "runs")
    assert len(runs) == 8 and not unfinished
    table = table1(runs).set_index("method")
    row = table.loc["cac"]
    # mean 4, s = √(((−3)² + (−2)² + (−1)² + 6²)/3) = √(50/3); half-width 1.96·s/√4.
    assert row["mauc_mean"] == pytest.approx(4.0)
    assert row["mauc_ci95"] == pytest.approx(1.96 * np.sqrt(50 / 3) / 2)
    # IQM of 4 values drops one each side: mean(2, 3).
    assert row["mauc_iqm"] == pytest.approx(2.5)
    assert row["inference_ms"] == pytest.approx(0.065)
    assert table.loc["cac-no-entropy", "mauc_mean"] == pytest.approx(5.0)
    assert (row["paper_mauc"], row["paper_ci95"]) == (1.7, 0.24)
    assert pd.isna(table.loc["cac-no-entropy", "paper_mauc"])
    assert interquartile_mean(np.array([5.0])) == 5.0
    low, high = bootstrap_ci(np.array([1.0, 2.0, 3.0, 10.0]))
    assert 1.0 <= low <= 2.5 <= high <= 10.0
    built = build_report(tmp_path / "runs", tmp_path / "report")
    assert built["runs"] == 8
    md = (tmp_path / "report" / "table1.md").read_text()
    assert "| cac | car | quick | 1,000 | 4 | 4.00 ± 4" in md and "cac-no-entropy" in md
    cac_row = next(line for line in md.splitlines() if line.startswith("| cac | car"))
    assert cac_row.endswith("| 1.7 ± 0.24 |")  # the paper's Table 1 beside it
    ablation_row = next(line for line in md.splitlines() if line.startswith("| cac-no-entropy"))
    assert ablation_row.endswith("| – |")  # not in the paper's table
    curves = pd.read_csv(tmp_path / "report" / "figure2_curves.csv")
    assert set(curves["method"]) == {"cac", "cac-no-entropy"}


def test_report_keeps_presets_and_budgets_apart(tmp_path):
    runs = tmp_path / "runs"
    for seed, value in enumerate([1.0, 3.0]):
        _fake_run(runs, "ppo", "car", seed, value, 0.05)
    _fake_run(runs, "ppo", "car", 0, 10.0, 0.05, preset="smoke", total_steps=3000, name="smoke")
    _fake_run(runs, "ppo", "car", 0, 20.0, 0.05, total_steps=2000, name="longer")
    table = table1(find_runs(runs)[0])
    rows = {(r.preset, r.total_steps): r for r in table.itertuples()}
    assert set(rows) == {("quick", 1000), ("quick", 2000), ("smoke", 3000)}
    assert (rows["quick", 1000].seeds, rows["quick", 1000].mauc_mean) == (2, 2.0)
    assert rows["quick", 1000].seed_list == "0, 1"
    assert (rows["smoke", 3000].seeds, rows["smoke", 3000].mauc_mean) == (1, 10.0)
    assert list(table["preset"]) == ["smoke", "quick", "quick"]  # preset order, then budget

    build_report(runs, tmp_path / "report")
    md = (tmp_path / "report" / "table1.md").read_text()
    assert "| ppo | car | quick | 1,000 | 2 | 2.00 ±" in md
    assert "| ppo | car | smoke | 3,000 | 1 | 10.00 |" in md
    readme = (tmp_path / "report" / "README.md").read_text()
    assert "Rows are per (method, system, preset, budget)" in readme
    assert "| ppo | car | quick | 1,000 | 2 | 0, 1 | 1,000 |" in readme
    assert "ppo on car (smoke, 3,000 steps; quick, 1,000 steps; quick, 2,000 steps)" in readme
    curves = pd.read_csv(tmp_path / "report" / "figure2_curves.csv")
    assert set(zip(curves["preset"], curves["total_steps"], strict=True)) == set(rows)


def test_report_keeps_a_variant_of_a_method_apart(tmp_path):
    """Runs of one method with other hyper-parameters are another row, labelled with the fields
    they change, and the same seed in both is not a seed counted twice."""
    runs = tmp_path / "runs"
    for seed, value in enumerate([1.0, 3.0]):
        _fake_run(runs, "ppo", "car", seed, value, 0.05)
        _fake_run(runs, "ppo", "car", seed, 2 * value, 0.05, name=f"gae{seed}", **{GAE: 0.9})
    # Neither a field PPO never reads nor the thread count makes a variant.
    _fake_run(runs, "ppo", "car", 2, 5.0, 0.05, **{"cac.cmg_steps": 3, "threads": 2})
    table = table1(find_runs(runs)[0]).set_index("method")
    assert list(table.index) == ["ppo", f"ppo [{GAE}=0.9]"]
    assert (table.loc["ppo", "seeds"], table.loc["ppo", "mauc_mean"]) == (3, 3.0)
    assert table.loc[f"ppo [{GAE}=0.9]", "mauc_mean"] == 4.0
    assert pd.isna(table.loc[f"ppo [{GAE}=0.9]", "paper_mauc"])  # not the paper's PPO
    build_report(runs, tmp_path / "report")
    md = (tmp_path / "report" / "table1.md").read_text()
    assert f"| ppo [{GAE}=0.9] | car | quick | 1,000 | 2 | 4.00 ±" in md
    curves = pd.read_csv(tmp_path / "report" / "figure2_curves.csv")
    assert set(curves["method"]) == {"ppo", f"ppo [{GAE}=0.9]"}


def test_variant_names_what_a_run_changes_from_its_preset():
    from cac.runs import variant_of

    assert variant_of(preset_config("cac", "pvtol", "quick", 3)) == ""
    fixed = preset_config("cac-fixed-metric", "car", "smoke", 0, **{"cac.metric_scale": 1.0})
    assert variant_of(fixed) == "cac.metric_scale=1.0"
    cac = preset_config("cac", "car", "quick", 0, **{"cac.cmg_entropy": False, GAE: 0.5})
    # The no-entropy ablation is a method of its own, not a variant of CAC.
    assert (method_of(cac), variant_of(cac)) == ("cac-no-entropy", f"{GAE}=0.5")


def test_report_counts_a_run_without_its_figure_tables_in_table1_only(tmp_path):
    """A run scored before test/ held curve.csv and trajectory.csv is in Table 1 and left out
    of the figures, named; with none of them the figures are not drawn."""
    runs = tmp_path / "runs"
    for seed, value in enumerate([1.0, 3.0]):
        _fake_run(runs, "ppo", "car", seed, value, 0.05)
    older = next(runs.glob("*-1"))
    (older / "test" / CURVE_TABLE).unlink()
    built = build_report(runs, tmp_path / "report")
    assert (
        "| ppo | car | quick | 1,000 | 2 | 2.00 ±"
        in (tmp_path / "report" / "table1.md").read_text()
    )
    assert built["left_out_of_figures"] == [str(older)]
    curves = pd.read_csv(tmp_path / "report" / "figure2_curves.csv")
    assert set(curves["seed"]) == {0}
    readme = (tmp_path / "report" / "README.md").read_text()
    assert "1 of them lack `test/curve.csv`" in readme and "100 references × 10" in readme
    assert "`cac report --complete`" in readme
    (next(runs.glob("*-0")) / "test" / TRAJECTORY_TABLE).unlink()
    built = build_report(runs, tmp_path / "bare")
    assert len(built["left_out_of_figures"]) == 2
    assert not (tmp_path / "bare" / "figure2_tracking_error.png").exists()


def test_a_sweep_reuses_only_finished_runs_of_its_own_config(tmp_path):
    """--reuse copies a finished run of the job's config, and nothing else, and never over a
    run the sweep has; the sweep then reports the copy as finished."""
    source = tmp_path / "source"
    _fake_run(source, "ppo", "car", 0, 1.0, 0.05, name="runs/car/ppo/seed0")
    _fake_run(source, "ppo", "car", 1, 2.0, 0.05, name="runs/car/ppo/seed1", **{GAE: 0.9})
    _fake_run(source, "ppo", "car", 2, 3.0, 0.05, name="runs/car/ppo/seed2")
    (source / "runs/car/ppo/seed2/summary.json").unlink()  # unfinished
    (source / "runs/car/ppo/seed0/.lock").write_text("1\n")
    jobs = plan(["car"], ["ppo"], range(4), "quick", tmp_path / "study", {"total_steps": 1000})
    (Path(jobs[3].out) / "test").mkdir(parents=True)  # a run of its own already
    copied = reuse_finished(jobs, source)
    assert copied == {jobs[0].out: str(source / "runs/car/ppo/seed0")}
    reused = Path(jobs[0].out)
    assert not (reused / ".lock").exists()
    assert (reused / "summary.json").read_bytes() == (
        source / "runs/car/ppo/seed0/summary.json"
    ).read_bytes()
    assert not Path(jobs[1].out).exists() and not Path(jobs[2].out).exists()
    assert list(Path(jobs[3].out).iterdir()) == [Path(jobs[3].out) / "test"]
    assert reuse_finished(jobs, source) == {}  # copied once
    with pytest.raises(FileNotFoundError, match="holds no sweep"):
        reuse_finished(jobs, tmp_path / "nowhere")
    stray = Job("car", "ppo", 0, "quick", str(tmp_path / "seed0"), {"total_steps": 1000})
    with pytest.raises(ValueError, match="not a sweep's job directory"):
        reuse_finished([stray], source)
    assert not find_runs(tmp_path / "study")[1]  # no temporary copy left to be found

    fresh = plan(["car"], ["ppo"], range(1), "quick", tmp_path / "fresh", {"total_steps": 1000})
    (result,) = run_sweep(fresh, tmp_path / "fresh", workers=1, progress=False, reuse=source)
    assert result["status"] == "skipped" and result["summary"]["mauc_mean"] == 1.0
    origin = str(source / "runs/car/ppo/seed0")
    assert result["reused_from"] == origin
    (again,) = run_sweep(fresh, tmp_path / "fresh", workers=1, progress=False)
    assert again["reused_from"] == origin  # still attributed on a rerun without --reuse
    recorded = json.loads((tmp_path / "fresh" / "sweep.json").read_text())["results"]
    assert [r["reused_from"] for r in recorded] == [origin]


def test_report_skips_runs_a_sweep_set_aside(tmp_path):
    """check_existing moves a stale run to DIR.replaced-K; the report does not count it."""
    runs = tmp_path / "runs"
    _fake_run(runs, "ppo", "car", 0, 1.0, 0.05)
    _fake_run(runs, "ppo", "car", 0, 9.0, 0.05, name="car-ppo-0.replaced-1")
    found, unfinished = find_runs(runs)
    assert [r.path.name for r in found] == ["car-ppo-0"] and not unfinished
    assert table1(found).loc[0, "mauc_mean"] == 1.0


def test_report_pools_several_sweeps_and_refuses_one_given_twice(tmp_path, capsys):
    """Sweeps run side by side (one writer per root) are reported together; naming one root
    twice would count its runs twice and is refused."""
    _fake_run(tmp_path / "a", "ppo", "car", 0, 1.0, 0.05)
    _fake_run(tmp_path / "b", "ppo", "car", 1, 3.0, 0.05)
    _fake_run(tmp_path / "b", "c3m", "car", 0, 5.0, 0.05)
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    md = (out / "table1.md").read_text()
    assert "| ppo | car | quick | 1,000 | 2 | 2.00 ±" in md and "| c3m | car |" in md
    assert f"`{tmp_path / 'a'}`, `{tmp_path / 'b'}`" in (out / "README.md").read_text()
    capsys.readouterr()
    twice = ["report", str(tmp_path / "a"), str(tmp_path / "a"), "--out", str(out)]
    assert main(twice) == 2
    assert "is not empty" in capsys.readouterr().err  # the first report is kept
    assert main([*twice, "--force"]) == 2
    assert "the same run directory given twice" in capsys.readouterr().err


def test_report_refuses_a_run_counted_twice(tmp_path, capsys):
    runs = tmp_path / "runs"
    _fake_run(runs, "ppo", "car", 0, 1.0, 0.05)
    _fake_run(runs, "ppo", "car", 1, 2.0, 0.05)
    _fake_run(runs, "ppo", "car", 0, 1.0, 0.05, name="copy-of-seed0")
    with pytest.raises(ValueError, match=r"car-ppo-0 and .*copy-of-seed0 are both ppo on car"):
        table1(find_runs(runs)[0])
    assert main(["report", str(runs), "--out", str(tmp_path / "report")]) == 2
    err = capsys.readouterr().err
    assert "would count seed 0 twice" in err and "copy-of-seed0" in err and "car-ppo-0" in err
    assert not (tmp_path / "report" / "table1.md").exists()
    # Another preset, budget or seed is another run, not a copy.
    _fake_run(runs, "ppo", "car", 0, 1.0, 0.05, name="copy-of-seed0-smoke", preset="smoke")
    (runs / "copy-of-seed0" / "summary.json").unlink()
    assert len(table1(find_runs(runs)[0])) == 2


def test_report_without_runs_is_an_error(tmp_path, capsys):
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "no finished runs" in capsys.readouterr().err


def _sweep_argv(out, *extra):
    argv = ["sweep", "--systems", "car", "--algos", "lqr", "--seeds", "1", "--preset", "smoke"]
    return [*argv, "--out", str(out), "--workers", "1", "--json", *extra]


def test_a_sweep_never_reports_a_run_of_another_config(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(_sweep_argv(out)) == 0
    capsys.readouterr()
    # The same sweep with another setting: the finished run is not "skipped" as if it fitted.
    assert main(_sweep_argv(out, "--set", "lqr.q=2.0")) == 2
    err = capsys.readouterr().err
    assert "1 job(s) would report a run of another config" in err and "lqr.q: 1.0 → 2.0" in err
    assert main(_sweep_argv(out, "--set", "lqr.q=2.0", "--force")) == 0
    assert json.loads(capsys.readouterr().out)["done"] == 1
    run = out / "runs" / "car" / "lqr" / "seed0"
    assert json.loads((run / "config.json").read_text())["lqr"]["q"] == 2.0
    moved = run.with_name("seed0.replaced-1")
    assert json.loads((moved / "config.json").read_text())["lqr"]["q"] == 1.0
    assert (moved / "summary.json").is_file()


def test_a_job_named_twice_is_refused(tmp_path):
    with pytest.raises(ValueError, match="a system, method or seed is named twice"):
        plan(["car", "car"], ["ppo"], [0], "smoke", tmp_path)


def test_force_moves_no_run_another_process_is_writing(tmp_path, capsys):
    from cac.rundir import RunLock

    out = tmp_path / "sweep"
    assert main(_sweep_argv(out)) == 0
    capsys.readouterr()
    run = out / "runs" / "car" / "lqr" / "seed0"
    writer = RunLock(run).acquire()  # e.g. a `cac train --out` aimed into the sweep
    try:
        assert main(_sweep_argv(out, "--set", "lqr.q=2.0", "--force")) == 2
        assert "is being written by another process" in capsys.readouterr().err
        assert json.loads((run / "config.json").read_text())["lqr"]["q"] == 1.0
        assert not run.with_name("seed0.replaced-1").exists()
    finally:
        writer.release()


def test_a_setting_the_method_never_reads_leaves_its_runs_current(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(_sweep_argv(out)) == 0
    capsys.readouterr()
    # LQR reads lqr and cac.dynamics only: PPO's update is not its config, so a sweep that adds
    # PPO with another update trains PPO and keeps LQR's run.
    both = [arg if arg != "lqr" else "lqr,ppo" for arg in _sweep_argv(out, "--set", "ppo.epochs=1")]
    assert main(both) == 0
    assert json.loads(capsys.readouterr().out)["skipped"] == 1
    assert main(_sweep_argv(out, "--set", "cac.dynamics.lr=0.01")) == 2
    assert "cac.dynamics.lr" in capsys.readouterr().err
    # A setting no method of the sweep reads is refused: it would change nothing.
    assert main(_sweep_argv(out, "--set", "ppo.epochs=3")) == 2
    assert "lqr does not read ppo.epochs" in capsys.readouterr().err


def test_used_config_keeps_the_scalars_and_the_named_sections():
    from cac.algos.config import TrainConfig, to_dict
    from cac.algos.registry import algorithm_class

    data = to_dict(TrainConfig(algo="lqr"))
    used = algorithm_class("lqr").used_config(data)
    assert set(used) == {
        "system",
        "algo",
        "preset",
        "seed",
        "total_steps",
        "eval_every",
        "checkpoint_every",
        "threads",
        "lqr",
        "cac",
    }
    assert set(used["cac"]) == {"dynamics"} and used["lqr"] == data["lqr"]
    # cac.metric_weights is cac-fixed-metric's, inside the section CAC reads.
    unread = {k: v for k, v in data["cac"].items() if k != "metric_weights"}
    before = copy.deepcopy(data)
    assert algorithm_class("cac").used_config(data)["cac"] == unread
    assert data == before  # the caller's dict keeps the field
    fixed = algorithm_class("cac-fixed-metric").used_config(data)["cac"]
    assert fixed == {"metric_scale": 5.0, "metric_weights": [], "reward_form": "squared"}


def test_a_saved_config_that_predates_an_option_counts_it_at_its_default():
    from cac.algos.config import TrainConfig, replace, to_dict
    from cac.algos.registry import algorithm_class

    cac = algorithm_class("cac")
    wanted = TrainConfig(algo="cac")
    older = to_dict(wanted)
    del older["cac"]["actor_certificate"]  # written before the option existed
    assert cac.config_changes(older, wanted) == []
    penalised = replace(wanted, {"cac.actor_certificate": 1.0})
    assert cac.config_changes(older, penalised) == ["cac.actor_certificate: 0.0 → 1.0"]
    older["cac"]["gone"] = 1  # a field removed since: compared as saved, so named
    assert "cac.gone: 1 → None" in cac.config_changes(older, wanted)


def test_a_second_sweep_into_the_same_root_is_refused(tmp_path):
    from cac.rundir import RunLock

    jobs = plan(["car"], ["lqr"], [0], "smoke", tmp_path)
    held = RunLock(tmp_path).acquire()  # a sweep already writing there
    try:
        with pytest.raises(RuntimeError, match="being written by another process"):
            run_sweep(jobs, tmp_path, workers=1, progress=False)
    finally:
        held.release()
    assert not (tmp_path / "runs").exists()  # nothing was trained or moved
    assert run_sweep(jobs, tmp_path, workers=1, progress=False)[0]["status"] == "done"


def test_a_bad_set_key_is_refused_before_any_job_starts(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(_sweep_argv(out, "--set", "ppo.bogus=1")) == 2
    assert "unknown config field ppo.bogus" in capsys.readouterr().err
    assert not (out / "runs").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_sweep(tmp_path):
    script = (
        "from cac.experiments.sweep import Job, run_sweep\n"
        f"jobs = [Job('car', 'ppo', s, 'smoke', r'{tmp_path}/run{{}}'.format(s),"
        " {'total_steps': 10**8}) for s in range(2)]\n"
        f"run_sweep(jobs, r'{tmp_path}', workers=2, progress=False)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script])
    children: list[int] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        children = children_of(parent.pid)
        if len(list(tmp_path.glob("run*/config.json"))) == 2:
            break
        time.sleep(0.5)
    assert len(children) >= 2, "the sweep did not start its workers"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(alive(pid) for pid in children):
        time.sleep(0.2)
    assert not [pid for pid in children if alive(pid)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_an_interrupted_sweep_ends_its_workers_at_once(tmp_path):
    """An error in the sweep's process (here a Ctrl-C while it takes a progress report) ends
    the workers and reaches the caller, rather than waiting for every queued job to finish."""
    script = (
        "import json, os, time\n"
        "from cac.experiments.sweep import Job, _local\n"
        "from tests.procs import alive, workers_of\n"
        f"groups = [[Job('car', 'ppo', s, 'smoke', r'{tmp_path}/run{{}}'.format(s),"
        " {'total_steps': 10**8})] for s in range(3)]\n"
        "workers = []\n"
        "def on_report(out, steps):\n"
        "    if steps > 0:\n"
        "        workers.extend(workers_of(os.getpid()))\n"
        "        raise KeyboardInterrupt\n"
        "try:\n"
        "    list(_local(groups, 2, on_report))\n"
        "except KeyboardInterrupt:\n"
        "    deadline = time.monotonic() + 15\n"
        "    while time.monotonic() < deadline and any(map(alive, workers)):\n"
        "        time.sleep(0.2)\n"
        "    print(json.dumps({'workers': workers, 'alive': [p for p in workers if alive(p)]}))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script],
        cwd=Path(__file__).parents[1],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(result["workers"]) == 2 and result["alive"] == []
