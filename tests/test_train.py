import dataclasses
import json
import math
import shutil

import pandas as pd
import pytest
import torch

from cac.algos.config import TrainConfig, from_dict, replace, to_dict
from cac.algos.loop import Trainer, load_checkpoint
from cac.algos.presets import parse_overrides, preset_config
from cac.certificates.ccm import closed_loop
from cac.cli import main
from cac.rl.ppo import flatten
from cac.runs import evaluate_run

TIMING = ["wall_seconds"]


def _train(tmp_path, name, algo="cac", seed=1, **overrides):
    config = preset_config(algo, "car", "smoke", seed=seed, **overrides)
    return Trainer(config, tmp_path / name, progress=False, log=lambda m: None)


def _metrics(run_dir):
    return pd.read_csv(run_dir / "metrics.csv").drop(columns=TIMING)


@pytest.mark.parametrize("algo", ["cac", "ppo"])
def test_same_seed_gives_identical_runs(tmp_path, algo):
    a = _train(tmp_path, "a", algo).train()
    b = _train(tmp_path, "b", algo).train()
    pd.testing.assert_frame_equal(_metrics(tmp_path / "a"), _metrics(tmp_path / "b"))
    assert a["mauc_mean"] == b["mauc_mean"]
    other = _train(tmp_path, "c", algo, seed=2).train()
    assert other["mauc_mean"] != a["mauc_mean"]


@pytest.mark.parametrize("algo", ["cac", "ppo", "c3m"])
def test_resume_after_interruption_reaches_the_same_result(tmp_path, algo):
    whole = _train(tmp_path, "whole", algo).train()
    interrupted = _train(tmp_path, "part", algo).train(max_updates=3)
    assert interrupted["interrupted"]
    with pytest.raises(ValueError, match="already holds a run"):
        _train(tmp_path, "part", algo)
    config = preset_config(algo, "car", "smoke", seed=1)
    resumed = Trainer(config, tmp_path / "part", resume=True, progress=False, log=lambda m: None)
    assert resumed.state.iteration == 3
    final = resumed.train()
    pd.testing.assert_frame_equal(_metrics(tmp_path / "whole"), _metrics(tmp_path / "part"))
    assert final["mauc_mean"] == whole["mauc_mean"]
    assert final["env_steps"] == whole["env_steps"] <= config.total_steps


def test_run_directory_contents_and_budget(tmp_path):
    summary = _train(tmp_path, "run").train()
    run = tmp_path / "run"
    expected = {"config.json", "metrics.csv", "checkpoint.pt", "policy.pt", "metric.pt"}
    assert expected | {"dynamics", "test", "summary.json"} <= {p.name for p in run.iterdir()}
    saved = json.loads((run / "config.json").read_text())
    assert from_dict(TrainConfig, saved) == preset_config("cac", "car", "smoke", seed=1)
    # Every simulated step counts: the dynamics data plus all rollouts.
    metrics = pd.read_csv(run / "metrics.csv")
    dynamics_steps = int(metrics["env_steps"].iloc[0]) - 16 * 16
    assert dynamics_steps > 0
    assert summary["env_steps"] == dynamics_steps + len(metrics) * 16 * 16
    assert metrics["validation_mauc"].notna().any()
    # The CMG is counted: the warm-up, then 4 steps a phase (one pass over the 256 states),
    # a phase every 3rd update, 64 states a step.
    phases, warmup = -(-len(metrics) // 3), summary["cmg_warmup_steps_taken"]
    assert 1 <= warmup <= 5
    assert summary["cmg_steps"] == warmup + 4 * phases
    assert summary["cmg_samples"] == 64 * summary["cmg_steps"]
    assert metrics["cmg_steps"].dropna().iloc[-1] == summary["cmg_steps"]
    payload = load_checkpoint(run / "checkpoint.pt")
    assert payload["run"]["iteration"] == len(metrics)
    assert evaluate_run(run, "validation")["bank"] == "validation"


def test_corrupt_or_mismatched_checkpoints_give_clear_errors(tmp_path):
    trainer = _train(tmp_path, "run")
    trainer.train(max_updates=2)
    run = tmp_path / "run"
    good = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(good[: len(good) // 2])
    config = preset_config("cac", "car", "smoke", seed=1)
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        Trainer(config, run, resume=True, progress=False, log=lambda m: None)
    payload = torch.load(__import__("io").BytesIO(good), weights_only=True)
    payload["ppo"]["policy"] = {"bogus": torch.zeros(1)}
    torch.save(payload, run / "checkpoint.pt")
    with pytest.raises(ValueError, match="does not match this run"):
        Trainer(config, run, resume=True, progress=False, log=lambda m: None)
    other = replace(config, {"ppo.epochs": 3})
    with pytest.raises(ValueError, match="different config"):
        Trainer(other, run, resume=True, progress=False, log=lambda m: None)
    torch.save({"kind": "something else"}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a cac run checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_config_validation_names_the_field():
    base = TrainConfig()
    with pytest.raises(ValueError, match=r"unknown config field ppo\.nope"):
        replace(base, {"ppo.nope": 1})
    with pytest.raises(ValueError, match=r"ppo\.num_envs must be an integer"):
        replace(base, {"ppo.num_envs": "many"})
    with pytest.raises(ValueError, match=r"cac\.ccm\.lam must lie in \(0, 1000\]"):
        replace(base, {"cac.ccm.lam": -1.0})
    with pytest.raises(ValueError, match="unknown system"):
        TrainConfig(system="boat")
    assert from_dict(TrainConfig, to_dict(base)) == base


def test_set_arguments_parse_json_values_and_refuse_malformed_pairs():
    pairs = ["total_steps=3000", "ppo.actor_hidden=[32, 32]", "cac.reward_form=distance"]
    assert parse_overrides([*pairs, "ppo.bound_mean=true"]) == {
        "total_steps": 3000,
        "ppo.actor_hidden": [32, 32],
        "cac.reward_form": "distance",
        "ppo.bound_mean": True,
    }
    with pytest.raises(ValueError, match="--set takes key=value, got 'total_steps'"):
        parse_overrides(["total_steps"])
    with pytest.raises(ValueError, match="seed is chosen with --seed"):
        parse_overrides(["seed=3"])


def test_a_partial_section_keeps_its_parent_fields_defaults():
    # CAC's CMG loss is not the paper's (SPEC §13.1); C3M's is. A partial cac.ccm keeps CAC's.
    config = from_dict(TrainConfig, {"cac": {"ccm": {"lam": 1.0}}})
    assert (config.cac.ccm.lam, config.cac.ccm.pd_form, config.cac.ccm.w2_squared) == (
        1.0,
        "max",
        True,
    )
    assert (config.c3m.ccm.pd_form, config.c3m.ccm.w2_squared) == ("random", False)
    with pytest.raises(ValueError, match=r"cac\.ccm\.lam must lie in \(0, 1000\]"):
        from_dict(TrainConfig, {"cac": {"ccm": {"lam": 0.0}}})


def test_too_small_a_budget_is_an_error(tmp_path):
    from cac.algos.loop import fit_run
    from cac.algos.presets import preset_config

    with pytest.raises(ValueError, match="leaves no PPO update"):
        _train(tmp_path, "tiny", "ppo", total_steps=100).train()
    # A fitted controller's budget must hold the data its model is fitted to.
    config = preset_config("lqr", "car", "smoke", total_steps=10)
    with pytest.raises(ValueError, match="total_steps 10 cannot hold the dynamics data"):
        fit_run(config, tmp_path / "lqr", progress=False, log=lambda m: None)
    assert not (tmp_path / "lqr").exists()


def test_train_and_eval_commands(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--system", "turtlebot", "--algo", "ppo", "--preset", "smoke"]
    assert main([*argv, "--out", str(out), "--set", "ppo.epochs=1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {"mauc_mean", "mauc_ci95", "inference_ms", "env_steps", "cpu"} <= set(summary)
    assert main(["eval", str(out), "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert evaluated["mauc_mean"] == summary["mauc_mean"]
    assert main(["eval", str(out), "--bank", "validation"]) == 0
    assert "validation bank: MAUC" in capsys.readouterr().out
    assert main([*argv, "--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main([*argv, "--out", str(tmp_path / "x"), "--set", "ppo.bogus=1"]) == 2
    assert "unknown config field ppo.bogus" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "missing")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_cac_run_feeds_certify(tmp_path, capsys):
    _train(tmp_path, "run").train()
    run = tmp_path / "run"
    argv = ["certify", "--dynamics", str(run / "dynamics"), "--metric", str(run / "metric.pt")]
    assert main([*argv, "--policy", str(run / "policy.pt"), "--samples", "32", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "policy mean"


def test_certify_takes_the_runs_own_rate(tmp_path, capsys):
    """A metric trained at λ = 0.2 is certified at 0.2 unless --lam says otherwise."""
    _train(tmp_path, "run", **{"cac.ccm.lam": 0.2}).train()
    run = tmp_path / "run"
    argv = ["certify", "--dynamics", str(run / "dynamics"), "--metric", str(run / "metric.pt")]
    assert main([*argv, "--samples", "16", "--episodes", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["lam"] == 0.2
    assert main([*argv, "--samples", "16", "--episodes", "0", "--lam", "0.3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["lam"] == 0.3
    # C3M's metric is certified at C3M's rate, not at CAC's section of the same config.
    c3m = tmp_path / "c3m"
    train = ["train", "--system", "car", "--algo", "c3m", "--preset", "smoke"]
    assert main([*train, "--set", "c3m.ccm.lam=0.3", "--out", str(c3m), "--json"]) == 0
    capsys.readouterr()
    argv = ["certify", "--dynamics", str(c3m / "dynamics"), "--metric", str(c3m / "metric.pt")]
    assert main([*argv, "--samples", "16", "--episodes", "0", "--json"]) == 0
    open_loop = json.loads(capsys.readouterr().out)
    assert open_loop["lam"] == 0.3
    # Its controller is certified as a PPO or CAC actor is: on the states it visits, with its K.
    closed_loop = ["--policy", str(c3m / "policy.pt"), "--samples", "16", "--episodes", "0"]
    assert main([*argv, *closed_loop, "--json"]) == 0
    closed = json.loads(capsys.readouterr().out)
    assert closed["controller"] == "policy mean" and open_loop["controller"].startswith("open")
    assert closed["trajectory"] != open_loop["trajectory"]
    assert closed["uniform"]["true"].keys() == open_loop["uniform"]["true"].keys()
    # The file records its λ: a metric copied out of its run keeps it.
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(c3m / "metric.pt", alone / "metric.pt")
    argv = ["certify", "--dynamics", str(c3m / "dynamics"), "--metric", str(alone / "metric.pt")]
    assert main([*argv, "--samples", "16", "--episodes", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["lam"] == 0.3
    # A file saved before λ was recorded: its run's config gives it, or 0.5 outside a run.
    payload = torch.load(c3m / "metric.pt", weights_only=True)
    del payload["extra"]["lam"]
    for where, lam in ((c3m, 0.3), (alone, 0.5)):
        torch.save(payload, where / "metric.pt")
        metric = ["--metric", str(where / "metric.pt"), "--samples", "16", "--episodes", "0"]
        metric.append("--json")
        assert main(["certify", "--dynamics", str(c3m / "dynamics"), *metric]) == 0
        assert json.loads(capsys.readouterr().out)["lam"] == lam
    # Outside a run, and without a recorded λ, the policy's run gives it; then 0.5.
    outside = ["certify", "--dynamics", str(c3m / "dynamics"), "--metric", str(alone / "metric.pt")]
    for policy, lam in ((["--policy", str(run / "policy.pt")], 0.2), ([], 0.5)):
        assert main([*outside, *policy, "--samples", "16", "--episodes", "0", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["lam"] == lam
    # A fresh metric fitted to a run's policy is certified at that run's rate.
    fresh = ["certify", "--dynamics", str(run / "dynamics"), "--policy", str(run / "policy.pt")]
    fresh += ["--fit-steps", "1", "--fit-states", "16"]
    assert main([*fresh, "--samples", "16", "--episodes", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["lam"] == 0.2


def test_lqr_run_directory_works_with_eval(tmp_path, capsys):
    out = tmp_path / "lqr"
    argv = ["train", "--system", "car", "--algo", "lqr", "--preset", "smoke", "--out", str(out)]
    assert main([*argv, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["algo"] == "lqr" and summary["riccati_fallbacks"] >= 0
    assert summary["env_steps"] > 0
    assert main(["eval", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mauc_mean"] == summary["mauc_mean"]


def test_tensorboard_events_when_installed(tmp_path):
    pytest.importorskip("tensorboard")
    _train(tmp_path, "run", "ppo").train()
    assert any((tmp_path / "run" / "tensorboard").iterdir())


def test_fixed_metric_method_has_cacs_reward_shape_and_no_cmg(tmp_path, capsys):
    from cac.algos.methods import method_of
    from cac.runs import load_run_config

    out = tmp_path / "fixed"
    argv = ["train", "--system", "car", "--algo", "cac-fixed-metric", "--preset", "smoke"]
    assert main([*argv, "--out", str(out), "--json", "--set", "cac.metric_scale=2.0"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["algo"] == "cac-fixed-metric" and summary["mauc_mean"] > 0
    names = {p.name for p in out.iterdir()}
    assert "policy.pt" in names and not {"metric.pt", "dynamics"} & names
    config = load_run_config(out)
    assert method_of(config) == "cac-fixed-metric"
    trainer = Trainer(config, tmp_path / "again", progress=False, log=lambda m: None)
    error = torch.tensor([[0.5, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 1.0]])
    reward = trainer.algorithm.reward()(torch.zeros(2, 4), error)
    # r = 1/(1 + s‖δx‖²) with s = 2: 1/(1 + 0.5) and 1/(1 + 6).
    torch.testing.assert_close(reward, torch.tensor([1 / 1.5, 1 / 7.0]))
    trainer.close()
    # The distance form applies to it too: 1/(1 + √0.5) and 1/(1 + √6).
    distance = replace(config, {"cac.reward_form": "distance"})
    trainer = Trainer(distance, tmp_path / "distance", progress=False, log=lambda m: None)
    reward = trainer.algorithm.reward()(torch.zeros(2, 4), error)
    torch.testing.assert_close(reward, 1 / (1 + torch.tensor([0.5, 6.0]).sqrt()))
    trainer.close()
    # A constant diagonal, rescaled to trace n·s = 8: weights (1.5, 0.5, 1, 1) → diag(3, 1, 2, 2).
    shaped = replace(config, {"cac.metric_weights": (1.5, 0.5, 1.0, 1.0)})
    trainer = Trainer(shaped, tmp_path / "shaped", progress=False, log=lambda m: None)
    reward = trainer.algorithm.reward()(torch.zeros(2, 4), error)
    # δxᵀ diag(3, 1, 2, 2) δx: 3·0.25 = 0.75 and 3 + 1 + 2 = 6.
    torch.testing.assert_close(reward, torch.tensor([1 / 1.75, 1 / 7.0]))
    trainer.close()
    wrong = replace(config, {"cac.metric_weights": (1.0, 1.0)})
    with pytest.raises(ValueError, match="one weight per state coordinate of car"):
        Trainer(wrong, tmp_path / "wrong", progress=False, log=lambda m: None)
    assert not (tmp_path / "wrong" / "config.json").exists()  # refused before writing anything
    with pytest.raises(ValueError, match=r"cac\.metric_weights must be positive"):
        replace(config, {"cac.metric_weights": (1.0, 0.0, 1.0, 1.0)})


def _cac(tmp_path, name, **overrides):
    config = preset_config("cac", "car", "smoke", seed=1, **overrides)
    trainer = Trainer(config, tmp_path / name, progress=False, log=lambda m: None)
    return trainer, trainer.algorithm


def test_normalised_reward_is_scale_free(tmp_path):
    _, cac = _cac(tmp_path, "a", **{"cac.reward_metric": "normalised"})
    x = torch.rand(6, 4) * 2 - 1
    error = 0.3 * torch.randn(6, 4, generator=torch.Generator().manual_seed(0))
    reward = cac.reward()
    before = reward(x, error)
    # Multiplying the CMG's output Ŵ by 3 scales W by ~9 and M by ~1/9; the reward stays.
    with torch.no_grad():
        cac.cmg.mean_head.weight.mul_(3.0)
        cac.cmg.mean_head.bias.mul_(3.0)
    cac.cmg.config = dataclasses.replace(cac.cmg.config, w_lb=cac.cmg.config.w_lb * 9.0)
    torch.testing.assert_close(reward(x, error), before, rtol=1e-4, atol=1e-6)
    M = cac.reward_metric(x)
    traces = torch.diagonal(M, dim1=-2, dim2=-1).sum(-1)
    torch.testing.assert_close(traces, torch.full((6,), 4 * 5.0))


def test_blended_reward_metric_lies_between_the_learned_and_the_fixed(tmp_path):
    x = torch.rand(6, 4) * 2 - 1
    _, learned = _cac(tmp_path, "a")
    _, half = _cac(tmp_path, "b", **{"cac.reward_metric_blend": 0.5})
    _, full = _cac(tmp_path, "c", **{"cac.reward_metric_blend": 1.0})
    half.cmg.load_state_dict(learned.cmg.state_dict())
    full.cmg.load_state_dict(learned.cmg.state_dict())
    M = learned.reward_metric(x)
    eye = 5.0 * torch.eye(4).expand(6, 4, 4)
    torch.testing.assert_close(half.reward_metric(x), 0.5 * M + 0.5 * eye)
    torch.testing.assert_close(full.reward_metric(x), eye)  # cac-fixed-metric's M = s·I
    traces = torch.diagonal(half.reward_metric(x), dim1=-2, dim2=-1).sum(-1)
    torch.testing.assert_close(traces, torch.full((6,), 4 * 5.0))
    # Every eigenvalue is at least β·s: the floor under each coordinate's weight.
    assert torch.linalg.eigvalsh(half.reward_metric(x)).min() >= 2.5 - 1e-5
    with pytest.raises(ValueError, match=r"cac\.reward_metric_blend must lie in \[0, 1\]"):
        preset_config("cac", "car", "smoke", **{"cac.reward_metric_blend": 1.5})
    with pytest.raises(ValueError, match=r"needs cac\.reward_metric = 'normalised'"):
        preset_config(
            "cac", "car", "smoke", **{"cac.reward_metric_blend": 0.5, "cac.reward_metric": "raw"}
        )


def test_distance_form_is_the_unsquared_riemannian_distance(tmp_path):
    from cac.sim.rewards import metric_reward_from

    M = torch.diag(torch.tensor([4.0, 1.0])).expand(2, 2, 2)
    error = torch.tensor([[1.0, 0.0], [0.0, 3.0]])
    # δxᵀMδx = 4 and 9: squared 1/(1 + 4), 1/(1 + 9); distance 1/(1 + 2), 1/(1 + 3).
    torch.testing.assert_close(metric_reward_from(error, M), torch.tensor([0.2, 0.1]))
    torch.testing.assert_close(
        metric_reward_from(error, M, "distance"), torch.tensor([1 / 3, 0.25])
    )
    with pytest.raises(ValueError, match=r"cac\.reward_form must be one of squared, distance"):
        preset_config("cac", "car", "smoke", **{"cac.reward_form": "cubic"})


def test_sampled_metric_reward_is_reproducible_and_lets_the_entropy_act(tmp_path):
    options = {"cac.metric_sample": "phase"}
    _, cac = _cac(tmp_path, "a", **options)
    x = torch.rand(5, 4) * 2 - 1
    error = 0.3 * torch.randn(5, 4, generator=torch.Generator().manual_seed(1))
    generator = torch.Generator().manual_seed(7)
    noise_1, _ = cac.cmg.field_sample(generator)
    noise_2, _ = cac.cmg.field_sample(generator)
    cac.reward_noise = noise_1
    first = cac.reward()(x, error)
    cac.reward_noise = noise_2
    assert not torch.allclose(first, cac.reward()(x, error))  # samples differ
    again, _ = cac.cmg.field_sample(torch.Generator().manual_seed(7))
    torch.testing.assert_close(again, noise_1)  # ... and come from the generator
    # With a sampled metric the CMG's spread reaches the reward, so the entropy term changes
    # what the policy is trained on (smoke-level: the rewards of the two runs differ).
    with_entropy, _ = _cac(tmp_path, "b", **options)
    without, _ = _cac(tmp_path, "c", **options, **{"cac.cmg_entropy": False})
    with_entropy.train()
    without.train()
    a = pd.read_csv(tmp_path / "b" / "metrics.csv")["reward_mean"]
    b = pd.read_csv(tmp_path / "c" / "metrics.csv")["reward_mean"]
    assert not a.equals(b)


def test_sampled_metric_run_resumes_exactly(tmp_path):
    options = {"cac.metric_sample": "phase", "cac.reward_form": "distance"}
    whole, _ = _cac(tmp_path, "whole", **options)
    whole.train()
    part, _ = _cac(tmp_path, "part", **options)
    part.train(max_updates=4)
    config = preset_config("cac", "car", "smoke", seed=1, **options)
    Trainer(config, tmp_path / "part", resume=True, progress=False, log=lambda m: None).train()
    pd.testing.assert_frame_equal(_metrics(tmp_path / "whole"), _metrics(tmp_path / "part"))


def test_cmg_schedule_warm_up_target_and_shuffled_phases(tmp_path):
    from cac.rl.ppo import collect
    from cac.rl.storage import RolloutBuffer

    # A target no loss can miss: the warm-up stops after its first step.
    trainer, cac = _cac(
        tmp_path,
        "a",
        **{"cac.cmg_warmup_steps": 50, "cac.cmg_warmup_target": 1e9, "cac.cmg_steps": 3},
    )
    summary = trainer.train()
    assert summary["cmg_warmup_steps_taken"] == 1
    phases = -(-summary["updates"] // 3)
    assert summary["cmg_steps"] == 1 + 3 * phases
    # Shuffled minibatches: the closed loop computed once for all 256 states of the rollout
    # and sliced is the closed loop of the slice, so reusing it changes nothing.
    trainer, cac = _cac(tmp_path, "b", **{"cac.cmg_sampling": "shuffle", "cac.cmg_steps": 4})
    buffer = RolloutBuffer(16, 16, trainer.system.n, trainer.system.m)
    rollout = collect(trainer.env, [cac.policy], buffer, [trainer.generators["actions"]])
    obs = flatten(rollout.obs)
    whole = closed_loop(cac.model(), *obs[:3], cac.policy.mean, obs.t).detached()
    idx = torch.tensor([3, 200, 17, 64])
    part = closed_loop(cac.model(), *(f[idx] for f in obs[:3]), cac.policy.mean, obs.t[idx])
    for a, b in zip((term[idx] for term in whole), part, strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=1e-6)
    # 256 states in batches of 64: four steps see each state once.
    cac._cmg_phase(rollout, 4)
    assert cac.cmg_steps == 4 and cac.cmg_samples == 256
    trainer.close()


def test_a_certified_checkpoint_is_kept_over_any_uncertified_one(tmp_path, monkeypatch):
    from cac.algos.ppo import PPOAlgorithm

    calls = []

    def figures(self, evaluation, bank):
        calls.append(evaluation.mauc_mean)
        return {"validation_fake_certificate": float(len(calls) == 2)}

    monkeypatch.setattr(PPOAlgorithm, "validation_figures", figures)
    monkeypatch.setattr(
        PPOAlgorithm, "certified", lambda self, f: f["validation_fake_certificate"] == 1.0
    )
    config = preset_config("ppo", "car", "smoke", eval_every=1)
    summary = Trainer(config, tmp_path / "run", progress=False, log=lambda m: None).train()
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv")
    assert len(calls) > 2 and min(calls) < calls[1]  # the certified one is not the best MAUC
    assert summary["best_iteration"] == 2 and summary["best_certified"] is True
    assert summary["validation_mauc"] == pytest.approx(calls[1])
    assert metrics["validation_fake_certificate"].tolist()[:3] == [0.0, 1.0, 0.0]


def test_cac_logs_and_requires_the_certificate_of_its_checkpoints(tmp_path):
    config = preset_config("cac", "car", "smoke", **{"cac.checkpoint_certificate": 1.0})
    summary = Trainer(config, tmp_path / "run", progress=False, log=lambda m: None).train()
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv").dropna(subset=["validation_mauc"])
    fractions = metrics["validation_C_M_fraction"]
    assert fractions.between(0, 1).all()
    assert summary["best_certified"] == bool((fractions >= 1.0).any())
    with pytest.raises(ValueError, match=r"cac\.checkpoint_certificate"):
        preset_config("cac", "car", "smoke", **{"cac.checkpoint_certificate": 1.5})


def test_actor_certificate_penalty_is_logged_and_changes_training(tmp_path):
    """The penalty enters the actor's loss (so the run differs from CAC without it), is logged
    per update, and its identity-metric ablation is another penalty; off, no column."""
    plain = _train(tmp_path, "plain").train()
    assert "regulariser" not in pd.read_csv(tmp_path / "plain" / "metrics.csv")
    runs = {}
    for metric in ("cmg", "identity"):
        summary = _train(
            tmp_path,
            metric,
            **{"cac.actor_certificate": 1.0, "cac.actor_certificate_metric": metric},
        ).train()
        logged = pd.read_csv(tmp_path / metric / "metrics.csv")["regulariser"]
        assert logged.notna().all() and (logged >= 0).all() and logged.max() > 0
        assert summary["mauc_mean"] != plain["mauc_mean"]
        runs[metric] = logged
    assert not runs["cmg"].equals(runs["identity"])


@pytest.mark.parametrize("loop", ["smooth", "applied"])
def test_the_certificate_loop_reaches_the_cmg_the_penalty_and_the_checkpoint(
    tmp_path, monkeypatch, loop
):
    """``cac.certificate_loop = "applied"`` gives the CMG the plant's loop, the actor's penalty
    the plant's control and gain, and the checkpoint choice the applied certificate; "smooth"
    none of them. Spies record the calls; condition_stats returns distinct figures per loop."""
    import cac.algos.cac as cac_module
    from cac.certificates.ccm import ClosedLoop

    calls: list[str] = []
    applied, control = ClosedLoop.applied, cac_module.applied_control

    def loop_spy(self, system):
        calls.append("cmg")
        return applied(self, system)

    def control_spy(*args):
        calls.append("penalty")
        return control(*args)

    monkeypatch.setattr(ClosedLoop, "applied", loop_spy)
    monkeypatch.setattr(cac_module, "applied_control", control_spy)
    figures = {"C_M_negative_fraction": 0.25, "C_M_applied_negative_fraction": 0.75}
    monkeypatch.setattr(cac_module, "condition_stats", lambda *a, **k: figures)
    overrides = {
        "cac.certificate_loop": loop,
        "cac.actor_certificate": 1.0,
        "cac.checkpoint_certificate": 0.5,
    }
    summary = _train(tmp_path, loop, **overrides).train()
    logged = pd.read_csv(tmp_path / loop / "metrics.csv")
    assert logged["regulariser"].notna().all() and math.isfinite(summary["mauc_mean"])
    expected = 0.75 if loop == "applied" else 0.25
    assert (logged["validation_C_M_fraction"].dropna() == expected).all()
    assert set(calls) == ({"cmg", "penalty"} if loop == "applied" else set())


def test_the_certificate_loop_is_validated():
    with pytest.raises(ValueError, match=r"cac\.certificate_loop must be one of smooth, applied"):
        preset_config("cac", "car", "smoke", **{"cac.certificate_loop": "clipped"})


def test_wall_time_counts_validations_and_checkpoints(tmp_path, monkeypatch):
    """A run's wall time is end to end: the time spent validating and checkpointing between
    updates is part of it (each validation here is slowed by 0.5 s)."""
    import time

    validate = Trainer._validate

    def slow(self):
        time.sleep(0.5)
        return validate(self)

    monkeypatch.setattr(Trainer, "_validate", slow)
    summary = _train(tmp_path, "run", algo="ppo").train()
    validations = pd.read_csv(tmp_path / "run" / "metrics.csv")["validation_mauc"].notna()
    # The last validation ends the run; the ones before it are in its wall time.
    assert summary["wall_seconds"] >= 0.5 * (validations.sum() - 1)
    assert validations.sum() >= 3


def test_progress_shows_the_latest_validation_of_every_seed():
    from types import SimpleNamespace

    from cac.algos.loop import _postfix

    def trainer(rows, best):
        return SimpleNamespace(
            state=SimpleNamespace(rows=rows, best_mauc=best, env_steps=1000, wall_seconds=2.0)
        )

    rows = [{"validation_mauc": 3.0}, {}, {"validation_mauc": 2.0}, {}, {}]
    post = _postfix([trainer(rows, 2.0), trainer([{"validation_mauc": 1.0}, {}], 1.0)])
    assert post == {"steps/s": "1e+03", "val MAUC": "1.500", "best": "1.500"}
    assert "val MAUC" not in _postfix([trainer(rows, 2.0), trainer([{}, {}], float("inf"))])


def test_true_model_ablation_fits_nothing_and_resumes_exactly(tmp_path, capsys):
    """cac.true_model: the CMG sees the true system; no data steps, no dynamics/, and the
    run resumes to the same numbers; a method that does not read the field refuses it."""
    from cac.algos.presets import check_read
    from cac.algos.registry import algorithm_class

    options = {"cac.true_model": True}
    trainer = _train(tmp_path, "whole", **options)
    assert trainer.algorithm.model() is trainer.system
    summary = trainer.train()
    run = tmp_path / "whole"
    assert not (run / "dynamics").exists()
    metrics = pd.read_csv(run / "metrics.csv")
    assert summary["env_steps"] == len(metrics) * 16 * 16
    assert summary["cmg_steps"] > 0
    part = _train(tmp_path, "part", **options)
    part.train(max_updates=4)
    config = preset_config("cac", "car", "smoke", seed=1, **options)
    resumed = Trainer(config, tmp_path / "part", resume=True, progress=False, log=lambda m: None)
    assert resumed.algorithm.model() is resumed.system
    resumed.train()
    pd.testing.assert_frame_equal(_metrics(run), _metrics(tmp_path / "part"))
    # Every step of the budget went to rollouts; the learned model's run spent some on data.
    assert summary["env_steps"] == summary["updates"] * 16 * 16
    learned = _train(tmp_path, "learned").train()
    assert learned["updates"] < summary["updates"]
    # Certified without --dynamics: the true system stands in for the model.
    argv = ["certify", "--metric", str(run / "metric.pt"), "--samples", "16", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["dynamics"] == "true system"
    assert report["uniform"]["learned"] == report["uniform"]["true"]
    # ... but a run that planned with a learned model needs its --dynamics.
    argv = ["certify", "--metric", str(tmp_path / "learned" / "metric.pt"), "--samples", "16"]
    assert main(argv) == 2
    assert "pass --dynamics" in capsys.readouterr().err
    for algo in ("c3m", "lqr", "ppo"):
        assert not algorithm_class(algo).reads("cac.true_model")
        assert not algorithm_class(algo).uses_true_model(config)
        with pytest.raises(ValueError, match=r"cac\.true_model"):
            check_read([algo], ["car"], "smoke", options)
    assert algorithm_class("c3m").fits_model(config)
