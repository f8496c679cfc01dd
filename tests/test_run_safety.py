"""Run directories: nothing overwritten, one writer, clear errors instead of tracebacks."""

import errno
import json
import os

import pytest
import torch

from cac.cli import main

SMOKE = ["train", "--system", "car", "--preset", "smoke"]


def _train(out, *extra, algo="ppo"):
    return main([*SMOKE, "--algo", algo, "--out", str(out), "--json", *extra])


def test_a_directory_with_other_files_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "metrics.csv").write_text("my own numbers\n")
    (out / "notes.txt").write_text("do not touch\n")
    assert _train(out) == 2
    err = capsys.readouterr().err
    assert "is not empty and holds no run (metrics.csv, notes.txt)" in err and "--force" in err
    assert (out / "metrics.csv").read_text() == "my own numbers\n"
    assert not (out / "config.json").exists()
    assert _train(out, "--force") == 0
    assert (out / "notes.txt").read_text() == "do not touch\n"


def test_a_run_that_failed_before_it_started_can_be_retried(tmp_path, capsys):
    out = tmp_path / "run"
    # A config refused when it is read writes nothing at all...
    assert _train(out, "--set", "ppo.actor_hidden=[0]") == 2
    capsys.readouterr()
    assert not out.exists() or not any(out.iterdir())
    # ... and a run killed before its first checkpoint (config only) is started afresh.
    from cac.algos.config import to_dict
    from cac.algos.presets import preset_config

    out.mkdir(exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(preset_config("ppo", "car", "smoke"))))
    assert _train(out) == 0
    assert json.loads(capsys.readouterr().out)["mauc_mean"] > 0


@pytest.mark.parametrize("text", ['{"optimizer": "adam"}', "lr: 0.1\n", "[]"])
def test_a_config_json_of_another_tool_is_not_overwritten(tmp_path, capsys, text):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.json").write_text(text)
    assert _train(out) == 2
    assert "is not empty and holds no run (config.json)" in capsys.readouterr().err
    assert (out / "config.json").read_text() == text


def test_one_writer_per_run_directory(tmp_path):
    from cac.algos.loop import Trainer
    from cac.algos.presets import preset_config

    config = preset_config("ppo", "car", "smoke")
    first = Trainer(config, tmp_path / "run", progress=False, log=lambda m: None)
    with pytest.raises(
        RuntimeError, match=rf"being written by another process \(pid {os.getpid()}"
    ):
        Trainer(config, tmp_path / "run", resume=True, progress=False, log=lambda m: None)
    first.train(max_updates=1)  # returning releases the directory
    second = Trainer(config, tmp_path / "run", resume=True, progress=False, log=lambda m: None)
    assert second.state.iteration == 1
    second.close()


def test_a_killed_writers_pid_is_not_named_for_an_evaluation(tmp_path):
    """A SIGKILLed writer leaves its pid in the lock file; while an evaluation then holds the
    shared lock, a new writer is told of the evaluation, not of the dead writer."""
    from cac.rundir import RunLock

    (tmp_path / ".lock").write_text("999999999\n")  # no such process
    reader = RunLock(tmp_path, shared=True).acquire()
    try:
        with pytest.raises(RuntimeError, match=r"another process \(an evaluation\)"):
            RunLock(tmp_path).acquire()
    finally:
        reader.release()
    writer = RunLock(tmp_path).acquire()
    assert (tmp_path / ".lock").read_text() == f"{os.getpid()}\n"
    writer.release()


def test_stray_temporary_files_are_removed_on_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    capsys.readouterr()
    stray = out / ".checkpoint.pt.abc123.tmp"
    stray.write_bytes(b"half a checkpoint")
    assert _train(out, "--resume") == 0
    assert not stray.exists()


def test_resuming_with_another_config_names_the_fields(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    capsys.readouterr()
    assert _train(out, "--resume", "--set", "ppo.epochs=3") == 2
    assert "ppo.epochs: 2 → 3" in capsys.readouterr().err


def test_a_garbage_or_edited_config_is_named(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out) == 0
    capsys.readouterr()
    config = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**config, "system": "pvtol"}))
    assert main(["eval", str(out)]) == 2
    err = capsys.readouterr().err
    assert "policy.pt was trained for 'car', but the run's config.json names 'pvtol'" in err
    (out / "config.json").write_text("{not json")
    assert main(["eval", str(out)]) == 2
    assert f"{out / 'config.json'} is not valid JSON" in capsys.readouterr().err
    assert _train(out, "--resume") == 2
    assert "config.json is not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("system=pvtol", "system is chosen with --system, not with --set system="),
        ("seed=3", "seed is chosen with --seed, not with --set seed="),
        ("total_steps=1e100000", "total_steps must be an integer"),
    ],
)
def test_set_of_a_named_field_is_a_clear_error(tmp_path, capsys, flag, message):
    assert _train(tmp_path / "run", "--set", flag) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("algo", "flag", "message"),
    [
        ("ppo", "cac.metric_weights=[1,2,3,4]", "ppo does not read cac.metric_weights"),
        ("cac", "c3m.ccm.lam=0.3", "cac does not read c3m.ccm.lam"),
        ("cac", "cac.metric_weights=[1,2,3,4]", "cac does not read cac.metric_weights"),
        ("lqr", "ppo.epochs=3", "lqr does not read ppo.epochs"),
    ],
)
def test_a_setting_the_method_never_reads_is_refused(tmp_path, capsys, algo, flag, message):
    assert main(["config", "--system", "car", "--algo", algo, "--set", flag]) == 2
    assert message in capsys.readouterr().err
    out = tmp_path / "run"
    assert _train(out, "--set", flag, algo=algo) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
    seeds = ["train", "--system", "car", "--algo", algo, "--preset", "smoke", "--seeds", "0-1"]
    assert main([*seeds, "--out", str(out), "--set", flag]) == 2
    assert message in capsys.readouterr().err


def test_a_no_op_setting_of_a_field_the_method_does_not_read_passes():
    from cac.algos.presets import check_read

    # A config printed by `cac config` and fed back through --set resolves to itself.
    check_read(["cac"], ["car"], "quick", {"cac.metric_weights": []})
    with pytest.raises(ValueError, match=r"cac does not read cac\.metric_weights"):
        check_read(["cac"], ["car"], "quick", {"cac.metric_weights": [1, 2, 3, 4]})


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("cac.cmg_warmup_target=-1", "cac.cmg_warmup_target must be >= 0, got -1"),
        ("cac.ccm.lam=1e308", "lam must lie in (0, 1000], got 1e+308"),
        ("ppo.actor_hidden=[1.5]", "ppo.actor_hidden[0] must be an integer, got 1.5"),
        ("ppo.critic_hidden=[-1]", "ppo.critic_hidden must hold positive integers"),
        ("cac.dynamics.hidden=[64,0]", "cac.dynamics.hidden must hold positive integers"),
        ("sd_lqr.hidden=[0]", "sd_lqr.hidden must hold positive integers"),
        ('cac.metric_weights=[1,"a"]', "cac.metric_weights[1] must be a number"),
        ("ppo.lr_actor=Infinity", "ppo.lr_actor must be finite, got inf"),
        ("cac.cmg_warmup_target=NaN", "cac.cmg_warmup_target must be finite, got nan"),
        ("cac.dynamics.system=pvtol", "cac.dynamics.system is the run's own system ('car')"),
    ],
)
def test_a_bad_value_is_named_before_anything_is_written(tmp_path, capsys, flag, message):
    assert main(["config", "--system", "car", "--algo", "cac", "--set", flag]) == 2
    assert message in capsys.readouterr().err
    out = tmp_path / "run"
    assert _train(out, "--set", flag, algo="cac") == 2
    assert message in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_an_integral_float_is_an_integer(tmp_path, capsys):
    from cac.algos.presets import preset_config

    config = preset_config("ppo", "car", "smoke", total_steps=3e3)
    assert config.total_steps == 3000 and isinstance(config.total_steps, int)
    assert _train(tmp_path / "run", "--set", "total_steps=3e3") == 0
    assert json.loads(capsys.readouterr().out)["env_steps"] <= 3000
    assert _train(tmp_path / "run2", "--set", "total_steps=2.5e3x") == 2
    assert "total_steps must be an integer" in capsys.readouterr().err


def test_a_diverged_run_says_what_to_lower(tmp_path, capsys, monkeypatch):
    import cac.algos.ppo

    real_update = cac.algos.ppo.ppo_update

    def diverging(learners, rollouts, generators, regulariser=None):  # a huge learning rate
        stats = real_update(learners, rollouts, generators, regulariser)
        with torch.no_grad():
            for learner in learners:
                for p in learner.policy.parameters():
                    p.fill_(float("nan"))
        return stats

    monkeypatch.setattr(cac.algos.ppo, "ppo_update", diverging)
    assert _train(tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert "training diverged: after 1 updates the policy's actions are no longer finite" in err
    assert "lower ppo.lr_actor (now 0.0003)" in err


def test_certify_refuses_a_non_finite_rate(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["certify", "--dynamics", "d", "--metric", "m", "--lam", "nan"])
    assert "must be a positive finite number, got nan" in capsys.readouterr().err


def test_export_without_the_deploy_extra_says_which_to_install(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnxscript", None)  # as if it were not installed
    assert main(["export", str(tmp_path), "--out", str(tmp_path / "x.onnx")]) == 2
    assert 'the deploy extra installs: pip install "contraction-actor-critic[deploy]"' in (
        capsys.readouterr().err
    )


def test_a_full_disk_is_named(tmp_path, monkeypatch):
    from cac.io import atomic_write

    def full(_path):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match=r"could not write .*checkpoint\.pt: No space left"):
        atomic_write(tmp_path / "checkpoint.pt", full)

    def short_write(path):  # PyTorch's zip writer reports a full disk like this
        raise RuntimeError("[enforce fail at inline_container.cc:783] . unexpected pos 19008")

    with pytest.raises(OSError, match=r"could not write .*policy\.pt: no space left on device"):
        atomic_write(tmp_path / "policy.pt", short_write)
    assert list(tmp_path.iterdir()) == []

    def other(_path):
        raise RuntimeError("something else")

    with pytest.raises(RuntimeError, match="something else"):
        atomic_write(tmp_path / "x.pt", other)


def test_a_fractional_delay_is_not_an_integer():
    from cac.eval.perturb import parse_perturbation

    assert parse_perturbation("delay=2,seed=1e1").delay == 2
    with pytest.raises(ValueError, match=r"perturbation delay must be an integer, got '1\.5'"):
        parse_perturbation("delay=1.5")
