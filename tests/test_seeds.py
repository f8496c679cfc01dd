"""Seeds as a batch dimension (issue 14): the stacked learner is each seed's own PPO, a seed
trained in a group is the seed trained alone, and groups resume."""

import copy
import json

import pandas as pd
import pytest
import torch
from torch import nn

from cac.algos.loop import Trainer, train_seeds, train_together
from cac.algos.presets import preset_config
from cac.cli import _seed_list, main
from cac.experiments.sweep import auto_together, batches, plan
from cac.models.policy import Critic, GaussianPolicy, PolicyConfig
from cac.rl.stack import LearnerStack
from cac.sim.seeds import SeedEnvs
from cac.sim.tracking import Observation, TrackingEnv
from cac.systems import make_system


def _pairs(count, system):
    torch.manual_seed(0)
    return [(GaussianPolicy(PolicyConfig("car"), system), Critic(system)) for _ in range(count)]


def test_stacked_adam_and_clipping_are_torchs_per_seed():
    """Three seeds, the second skipping every other step (its KL stop): each row follows
    torch.optim.Adam after nn.utils.clip_grad_norm_ of that seed's own networks."""
    car = make_system("car")
    pairs = _pairs(3, car)
    alone = copy.deepcopy(pairs)
    stack = LearnerStack(pairs, (3e-4, 1e-3))
    optimisers = [
        (torch.optim.Adam(a.parameters(), lr=3e-4), torch.optim.Adam(c.parameters(), lr=1e-3))
        for a, c in alone
    ]
    g = torch.Generator().manual_seed(1)
    obs = Observation(*(torch.randn(3, 32, d, generator=g) for d in (4, 4, 2, 1)))

    def loss(policy_mean, value, log_std):  # large enough that clipping binds
        return 10 * policy_mean.pow(2).sum((-2, -1)) + value.pow(2).sum(-1) + log_std.sum(-1)

    for step in range(6):
        features = stack.features(obs)
        total = loss(stack.mean(features), stack.value(features), stack.log_std()).sum()
        grads = stack.gradients(total)
        stack.clip_(grads, 0.5)
        active = torch.tensor([True, step % 2 == 0, True])
        stack.adam_step_(grads, active)
        for s, ((actor, critic), (oa, oc)) in enumerate(zip(alone, optimisers, strict=True)):
            if not active[s]:
                continue
            o = Observation(*(f[s] for f in obs))
            oa.zero_grad()
            oc.zero_grad()
            loss(actor.mean(*o), critic(o), actor.std().log()).backward()
            nn.utils.clip_grad_norm_(actor.parameters(), 0.5)
            nn.utils.clip_grad_norm_(critic.parameters(), 0.5)
            oa.step()
            oc.step()
    for (actor, critic), (ref_actor, ref_critic) in zip(pairs, alone, strict=True):
        for mine, ref in ((actor, ref_actor), (critic, ref_critic)):
            for p, q in zip(mine.parameters(), ref.parameters(), strict=True):
                torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert stack.steps.tolist() == [6.0, 3.0, 6.0]
    # The optimiser state reads and writes torch's format.
    for part, optimiser in ((0, optimisers[1][0]), (1, optimisers[1][1])):
        mine, ref = stack.optimiser_state(1, part), optimiser.state_dict()
        assert mine["param_groups"] == ref["param_groups"]
        for i, entry in ref["state"].items():
            assert float(mine["state"][i]["step"]) == float(entry["step"])
            torch.testing.assert_close(mine["state"][i]["exp_avg_sq"], entry["exp_avg_sq"])
    fresh = LearnerStack(_pairs(1, car), (3e-4, 1e-3))
    fresh.load_optimiser(0, 0, optimisers[1][0].state_dict())
    fresh.load_optimiser(0, 1, optimisers[1][1].state_dict())
    torch.testing.assert_close(fresh.exp_avg[0], stack.exp_avg[1])
    with pytest.raises(ValueError, match="other parameters"):
        fresh.load_optimiser(0, 1, optimisers[1][0].state_dict())


def test_modules_are_views_of_their_stack_row():
    car = make_system("car")
    pairs = _pairs(2, car)
    stack = LearnerStack(pairs, (1e-3, 1e-3))
    with torch.no_grad():
        stack.flat[1].add_(1.0)
    obs = Observation(torch.zeros(1, 4), torch.zeros(1, 4), torch.zeros(1, 2), torch.zeros(1, 1))
    features = stack.features(Observation(*(f.expand(2, 1, -1) for f in obs)))
    torch.testing.assert_close(stack.mean(features)[1], pairs[1][0].mean(*obs))
    torch.testing.assert_close(stack.value(features)[1], pairs[1][1](obs))


def test_seed_environments_step_each_seed_as_alone():
    car = make_system("car")
    members, alone = [], []
    for seed in (3, 4):
        for group in (members, alone):
            env = TrackingEnv(car, 6)
            env.reset(seed)
            group.append(env)
    together = SeedEnvs(members)
    g = torch.Generator().manual_seed(0)
    for _ in range(120):  # long enough for episodes to end and restart
        action = 0.5 * torch.randn(12, 2, generator=g)
        out = together.step(action)
        for s, env in enumerate(alone):
            mine = env.step(action[6 * s : 6 * (s + 1)])
            for a, b in zip(mine.obs, out.obs, strict=True):
                assert torch.equal(a, b[6 * s : 6 * (s + 1)])
            assert torch.equal(mine.reward, out.reward[6 * s : 6 * (s + 1)])
    together.scatter()
    for a, b in zip(members, alone, strict=True):
        for key, value in a.state_dict().items():
            if key != "generator":
                assert repr(value) == repr(b.state_dict()[key])


def _metrics(path):
    """metrics.csv without what says how the seed was trained (wall time, group size)."""
    return pd.read_csv(path / "metrics.csv").drop(columns=["wall_seconds", "seeds_together"])


@pytest.mark.parametrize("algo", ["ppo", "cac"])
def test_a_seed_in_a_group_trains_as_it_does_alone(tmp_path, algo):
    configs = [preset_config(algo, "car", "smoke", seed=s) for s in (0, 1)]
    outs = [tmp_path / "group" / f"seed{s}" for s in (0, 1)]
    group = train_seeds(configs, outs, progress=False, log=lambda m: None)
    alone = train_seeds(configs[1:], [tmp_path / "alone"], progress=False, log=lambda m: None)
    # The same numbers, to the bit.
    pd.testing.assert_frame_equal(_metrics(outs[1]), _metrics(tmp_path / "alone"), check_exact=True)
    assert group[1]["mauc_mean"] == alone[0]["mauc_mean"]
    assert group[0]["mauc_mean"] != group[1]["mauc_mean"]
    # The same command twice gives the same numbers.
    again = train_seeds(configs, [tmp_path / "again" / f"seed{s}" for s in (0, 1)], progress=False)
    for a, b in zip(group, again, strict=True):
        assert a["mauc_mean"] == b["mauc_mean"]
        pd.testing.assert_frame_equal(_metrics(outs[0]), _metrics(tmp_path / "again" / "seed0"))


def test_a_group_killed_between_two_seeds_checkpoints_levels_and_resumes(tmp_path):
    configs = [preset_config("ppo", "car", "smoke", seed=s, checkpoint_every=1) for s in (0, 1)]
    whole = [tmp_path / "whole" / f"seed{s}" for s in (0, 1)]
    train_seeds(configs, whole, progress=False, log=lambda m: None)
    part = [tmp_path / "part" / f"seed{s}" for s in (0, 1)]

    def trainer(i):
        return Trainer(configs[i], part[i], resume=True, progress=False, log=lambda m: None)

    train_together([trainer(0), trainer(1)], max_updates=2, progress=False)
    train_together([trainer(0)], max_updates=3, progress=False)  # seed 0 runs ahead
    summaries = train_seeds(configs, part, resume=True, progress=False, log=lambda m: None)
    for a, b in zip(whole, part, strict=True):
        pd.testing.assert_frame_equal(_metrics(a), _metrics(b), check_exact=True)
    assert all(s["updates"] == summaries[0]["updates"] for s in summaries)


def test_seeds_of_different_configs_are_refused(tmp_path):
    configs = [
        preset_config("ppo", "car", "smoke", seed=0),
        preset_config("ppo", "car", "smoke", seed=1, **{"ppo.lr_actor": 1e-3}),
    ]
    with pytest.raises(ValueError, match=r"one config up to the seed.*lr_actor"):
        train_seeds(configs, [tmp_path / "a", tmp_path / "b"], progress=False)
    with pytest.raises(ValueError, match="its own output directory"):
        train_seeds(configs, [tmp_path / "a", tmp_path / "a"], progress=False)


def _tensors(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _tensors(v)
    elif isinstance(value, list | tuple):
        for v in value:
            yield from _tensors(v)


def test_cli_trains_seeds_into_one_directory_each(tmp_path, capsys):
    assert _seed_list("0-2,5,1") == [0, 1, 2, 5]
    argv = ["train", "--system", "car", "--algo", "ppo", "--preset", "smoke", "--json"]
    assert main([*argv, "--seeds", "3,1", "--out", str(tmp_path)]) == 0
    summaries = json.loads(capsys.readouterr().out)
    assert [s["seed"] for s in summaries] == [3, 1]
    assert (tmp_path / "seed3" / "summary.json").is_file()
    assert summaries[0]["seeds_together"] == 2
    # Each seed's files hold its own tensors, not the storage the seeds shared in training.
    for name in ("policy.pt", "checkpoint.pt"):
        payload = torch.load(tmp_path / "seed1" / name, weights_only=True)
        tensors = [t for t in _tensors(payload) if t.numel()]
        assert tensors and all(
            t.untyped_storage().nbytes() == t.numel() * t.element_size() for t in tensors
        )
    with pytest.raises(SystemExit):
        main([*argv, "--seeds", "4-2", "--out", str(tmp_path / "x")])
    assert "empty range" in capsys.readouterr().err
    assert main([*argv, "--seeds", "1", "--seed", "1", "--out", str(tmp_path / "y")]) == 2
    assert "give --seed or --seeds, not both" in capsys.readouterr().err


def test_sweep_groups_seeds_of_one_cell_and_keeps_workers_busy(tmp_path):
    jobs = plan(["car", "turtlebot"], ["ppo", "cac"], range(10), "smoke", tmp_path)
    groups = batches(jobs, 4)
    assert [len(g) for g in batches(jobs, None, workers=2)] == [10] * 4
    large = plan(["car"], ["ppo"], range(3), "smoke", tmp_path / "q", {"ppo.minibatch_size": 4096})
    fitted = plan(["car"], ["lqr"], range(3), "smoke", tmp_path / "q")
    assert [len(g) for g in batches(large + fitted, None, workers=1)] == [1] * 6
    assert [len(g) for g in groups] == [4, 4, 2] * 4
    assert all(len({(j.system, j.method) for j in g}) == 1 for g in groups)
    assert auto_together(jobs, workers=2) == 10
    assert auto_together(jobs[:10], workers=2) == 5
    assert auto_together(jobs[:10], workers=32) == 1
    # Seeds of other overrides are other cells: they never share a batch.
    other = plan(["car"], ["ppo"], range(2), "smoke", tmp_path / "b", {"ppo.lr_actor": 1e-3})
    assert [len(g) for g in batches(jobs[:2] + other, 10)] == [2, 2]
    assert [len(g) for g in batches(plan(["car"], ["lqr"], range(3), "smoke", tmp_path), 3)] == [
        1,
        1,
        1,
    ]


def test_a_diverged_seed_fails_alone_and_its_batch_goes_on(tmp_path, monkeypatch):
    import cac.algos.ppo
    from cac.experiments.sweep import run_jobs

    real_update = cac.algos.ppo.ppo_update

    def second_diverges(learners, rollouts, generators, regulariser=None):
        stats = real_update(learners, rollouts, generators, regulariser)
        if len(learners) == 2:
            with torch.no_grad():
                for p in learners[1].policy.parameters():
                    p.fill_(float("nan"))
        return stats

    monkeypatch.setattr(cac.algos.ppo, "ppo_update", second_diverges)
    jobs = plan(["car"], ["ppo"], range(2), "smoke", tmp_path)
    records = run_jobs(jobs)
    assert [r["status"] for r in records] == ["resumed", "failed"]  # seed 0 went on alone
    assert "no longer finite (seed 1)" in records[1]["error"]
    assert (tmp_path / "runs" / "car" / "ppo" / "seed0" / "summary.json").is_file()
