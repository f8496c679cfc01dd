import pytest
import torch

from cac.eval.banks import bank_seed, make_bank
from cac.eval.controllers import OpenLoop, make_controller
from cac.eval.harness import error_curve, evaluate, example_episode, rollout
from cac.eval.metrics import mauc
from cac.eval.timing import inference_time_ms
from cac.sim.tracking import MAX_SEED, Observation
from cac.systems import available_systems, make_system


def test_banks_are_fixed_and_disjoint_from_run_seeds():
    car = make_system("car")
    a, b = make_bank(car, "test"), make_bank(car, "test")
    assert torch.equal(a.references.x, b.references.x) and torch.equal(a.x_err, b.x_err)
    v = make_bank(car, "validation")
    assert not torch.equal(a.references.x, v.references.x)
    # SPEC §13.3: test 100 × 10, validation 20 × 5, the paper's 10 × 10 kept as its own bank.
    assert a.episodes == 1000 and a.references.size == 100
    assert v.episodes == 100 and v.references.size == 20
    paper = make_bank(car, "paper")
    assert paper.episodes == 100 and paper.references.size == 10
    splits = ("test", "validation", "paper")
    seeds = {bank_seed(s, split) for s in available_systems() for split in splits}
    assert len(seeds) == 3 * len(available_systems()) and min(seeds) > MAX_SEED
    with pytest.raises(ValueError, match="unknown bank 'train'"):
        bank_seed("car", "train")


def test_bank_errors_lie_in_Xe(system):
    bank = make_bank(system, "validation")
    assert bool((bank.x_err >= system.xe_min).all()) and bool((bank.x_err <= system.xe_max).all())


def test_evaluation_tables_and_mauc(system):
    bank = make_bank(system, "test", references=3, errors=2)
    result = evaluate(system, OpenLoop(system.m), bank)
    ep = result.episodes
    assert len(ep) == 6 and list(ep["reference"]) == [0, 0, 1, 1, 2, 2]
    assert len(result.steps) == int((ep["steps"] + 1).sum())
    r = result.rollout
    expected = mauc(r.error_norm / r.error_norm[:, :1], r.steps, r.length, system.dt)
    torch.testing.assert_close(torch.tensor(ep["mauc"].to_numpy()), expected)
    # A step row holds the state, the reference and the control at the same t.
    row = result.steps[(result.steps.episode == 1) & (result.steps.step == 2)].iloc[0]
    name = system.spec.state_names[0]
    assert row[f"x_{name}"] == pytest.approx(float(r.x[1, 2, 0]))
    assert row[f"xref_{name}"] == pytest.approx(float(r.x_ref[1, 2, 0]))
    assert bool((ep["steps"] <= ep["length"]).all())
    assert bool((ep.loc[~ep["terminated"], "steps"] == ep.loc[~ep["terminated"], "length"]).all())
    # Figure 2's curve: at step k, the mean over the episodes still running at k.
    curve = error_curve(result.steps).set_index("step")
    norm = r.error_norm / r.error_norm[:, :1]
    for k in (0, 1, int(r.steps.max())):
        alive = r.steps >= k
        assert curve.loc[k, "episodes"] == int(alive.sum())
        assert curve.loc[k, "norm_error"] == pytest.approx(float(norm[alive, k].mean()))
        assert curve.loc[k, "time"] == pytest.approx(k * system.dt)
    # Figure 6's episode: reference 0 at initial error 0, every step of it.
    example = example_episode(result)
    assert set(example["episode"]) == {0} and len(example) == int(r.steps[0]) + 1


def test_zero_feedback_from_the_reference_start_tracks_exactly(system):
    bank = make_bank(system, "test", references=2, errors=1)
    exact = type(bank)(
        bank.system, bank.split, bank.references, bank.ref_index, torch.zeros_like(bank.x_err)
    )
    r = rollout(system, OpenLoop(system.m), exact)
    assert float(r.error_norm.abs().max()) == 0.0


def test_rollout_rejects_another_systems_bank():
    with pytest.raises(ValueError, match="bank is for 'car'"):
        rollout(make_system("pvtol"), OpenLoop(2), make_bank(make_system("car")))


def test_unknown_controller():
    with pytest.raises(ValueError, match=r"unknown controller 'pid'.*open-loop"):
        make_controller("pid", make_system("car"))


def test_inference_time_is_positive_and_uses_one_state():
    seen = []

    def controller(obs: Observation):
        seen.append(obs.x.shape[0])
        return torch.zeros(obs.x.shape[0], 2)

    obs = Observation(torch.zeros(5, 4), torch.zeros(5, 4), torch.zeros(5, 2), torch.zeros(5, 1))
    ms = inference_time_ms(controller, obs, warmup=2, repeats=5)
    assert ms > 0 and set(seen) == {1} and torch.get_num_threads() >= 1


def test_clustered_interval_equals_the_interval_over_reference_means():
    from cac.eval.metrics import clustered_mean_ci95, mean_ci95

    # Two references, three episodes each: means 2 and 5, s = √4.5, half-width 1.96·s/√2.
    values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    mean, half = clustered_mean_ci95(values, [0, 0, 0, 1, 1, 1])
    assert mean == pytest.approx(3.5)
    assert half == pytest.approx(1.96 * 4.5**0.5 / 2**0.5)
    # Episodes of one reference move together, so the clustered interval is the wider one here.
    assert half > mean_ci95(values)[1]
    assert clustered_mean_ci95([1.0, 2.0], [7, 7]) == (1.5, None)


def test_evaluation_interval_is_clustered_by_reference(system):
    from cac.eval.metrics import clustered_mean_ci95

    bank = make_bank(system, "test", references=4, errors=3)
    result = evaluate(system, OpenLoop(system.m), bank)
    ep = result.episodes
    assert result.mauc_ci95 == clustered_mean_ci95(ep["mauc"].tolist(), ep["reference"].tolist())[1]


def test_turtlebot_patterns_bank_mixes_the_six_patterns():
    from cac.sim.references import TURTLEBOT_PATTERNS

    turtlebot = make_system("turtlebot")
    bank = make_bank(turtlebot, "patterns")
    assert len(TURTLEBOT_PATTERNS) == 6 and bank.episodes == 300
    clip = turtlebot.spec.ref_clip
    u = bank.references.u
    assert bool(
        (u >= clip * turtlebot.u_min - 1e-6).all() and (u <= clip * turtlebot.u_max + 1e-6).all()
    )
    # Straight references have ω ≡ 0, the others do not: both kinds are in the bank.
    turning = u[..., 1].abs().amax(dim=1) > 0
    assert bool(turning.any()) and bool((~turning).any())
    with pytest.raises(ValueError, match="turtlebot only"):
        make_bank(make_system("car"), "patterns")


def test_eval_command_writes_its_own_folder_beside_the_training_one(tmp_path, capsys):
    import hashlib
    import json

    import pandas as pd

    from cac.cli import main
    from cac.runs import find_runs

    run = tmp_path / "run"
    argv = ["train", "--system", "car", "--algo", "ppo", "--preset", "smoke", "--out", str(run)]
    assert main([*argv, "--set", "ppo.epochs=1", "--json"]) == 0
    trained = json.loads(capsys.readouterr().out)

    def digest(folder):
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir()}

    test_files = digest(run / "test")
    assert main(["eval", str(run), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    out = run / "eval-test"
    assert summary["out"] == str(out) and summary["run"] == str(run)
    assert summary["mauc_mean"] == trained["mauc_mean"]
    assert {p.name for p in out.iterdir()} == {
        "episodes.csv",
        "steps.csv",
        "curve.csv",
        "trajectory.csv",
        "tracking.png",
        "summary.json",
    }
    assert json.loads((out / "summary.json").read_text()) == summary
    assert pd.read_csv(out / "episodes.csv")["mauc"].mean() == pytest.approx(summary["mauc_mean"])
    assert digest(run / "test") == test_files  # training's final evaluation is left alone

    assert main(["eval", str(run), "--bank", "validation"]) == 0
    assert f"wrote {run / 'eval-validation' / 'episodes.csv'}" in capsys.readouterr().out
    assert summary["finished"] is True

    # A run another process is writing (still training) is not scored into its directory.
    from cac.rundir import RunLock

    writer = RunLock(run).acquire()
    try:
        assert main(["eval", str(run), "--bank", "validation"]) == 2
        assert "is being written by another process" in capsys.readouterr().err
    finally:
        writer.release()
    # Evaluations share the lock with each other, and keep a writer out while they hold it.
    other = RunLock(run, shared=True).acquire()
    try:
        assert main(["eval", str(run), "--bank", "validation"]) == 0
        capsys.readouterr()
        with pytest.raises(RuntimeError, match=r"written by another process \(an evaluation\)"):
            RunLock(run).acquire()
    finally:
        other.release()

    nominal = digest(out)
    for spelling in ("delay=2,noise=0.05", " noise=0.05 , delay=2.0"):
        assert main(["eval", str(run), "--perturb", spelling, "--json"]) == 0
        perturbed = json.loads(capsys.readouterr().out)
        assert perturbed["out"] == str(run / "eval-test-perturbed-noise=0.05,delay=2")
    assert perturbed["mauc_mean"] != summary["mauc_mean"]
    assert main(["eval", str(run), "--perturb", "delay=2,noise=0.05"]) == 0
    assert "on the test bank, perturbed noise=0.05,delay=2: MAUC" in capsys.readouterr().out
    assert digest(out) == nominal  # a perturbed evaluation has its own folder
    runs, unfinished = find_runs(tmp_path)
    assert [r.path for r in runs] == [run] and unfinished == []

    # A run killed before its end is scored on the best policy it saved, and says so.
    (run / "summary.json").unlink()
    assert main(["eval", str(run), "--bank", "validation", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["finished"] is False


def test_report_completes_the_figure_tables_of_an_older_run(tmp_path):
    """A run scored before test/ held curve.csv and trajectory.csv gets the same bytes from
    ``cac report --complete``; a recorded evaluation the controller does not repeat is refused."""
    import pandas as pd

    from cac.cli import main
    from cac.runs import complete_figure_tables, has_figure_tables

    run = tmp_path / "run"
    argv = ["train", "--system", "car", "--algo", "ppo", "--preset", "smoke", "--out", str(run)]
    assert main([*argv, "--set", "ppo.epochs=1", "--json"]) == 0
    written = {name: (run / "test" / name).read_bytes() for name in ("curve.csv", "trajectory.csv")}
    for name in written:
        (run / "test" / name).unlink()
    assert not has_figure_tables(run)
    assert main(["report", str(run), "--out", str(tmp_path / "report"), "--complete"]) == 0
    assert {name: (run / "test" / name).read_bytes() for name in written} == written
    assert (tmp_path / "report" / "figure2_tracking_error.png").is_file()
    recorded = pd.read_csv(run / "test" / "episodes.csv")
    for value, gap in ((recorded.loc[3, "mauc"] * 1.001, r"9\.99e-04"), (float("nan"), "nan")):
        for name in written:
            (run / "test" / name).unlink(missing_ok=True)
        episodes = recorded.copy()
        episodes.loc[3, "mauc"] = value
        episodes.to_csv(run / "test" / "episodes.csv", index=False)
        with pytest.raises(ValueError, match=f"differs from .* by up to {gap}"):
            complete_figure_tables(run)
        assert not has_figure_tables(run)
    built = main(["report", str(run), "--out", str(tmp_path / "again"), "--complete", "--json"])
    assert built == 0 and not has_figure_tables(run)  # refused, named, the report still built
    assert "not completed: `" in (tmp_path / "again" / "README.md").read_text()
