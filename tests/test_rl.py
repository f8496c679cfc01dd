import math

import pytest
import torch

from cac.models.policy import (
    Critic,
    GaussianPolicy,
    ObservationEncoder,
    PolicyConfig,
    PolicyController,
    load_policy,
    save_policy,
)
from cac.rl.gae import gae
from cac.rl.ppo import PPO, PPOConfig, collect, ppo_losses
from cac.rl.storage import RolloutBuffer
from cac.sim.tracking import Observation, TrackingEnv
from cac.systems import make_system


def test_gae_matches_hand_computation_with_terminated_and_truncated_steps():
    rewards = torch.tensor([[1.0, 1.0], [1.0, 2.0], [1.0, 3.0]])
    values = torch.tensor([[0.5, 1.0], [0.5, 1.0], [0.5, 1.0]])
    next_values = torch.tensor([[0.6, 2.0], [0.7, 5.0], [0.8, 0.5]])
    terminated = torch.tensor([[False, False], [False, True], [False, False]])
    truncated = torch.tensor([[False, True], [False, False], [False, False]])
    adv, ret = gae(rewards, values, next_values, terminated, terminated | truncated, 0.9, 0.8)
    # Env 0: no episode end; δ = (1.04, 1.13, 1.22), A = δₜ + 0.72·Aₜ₊₁.
    # Env 1: truncated at t = 0 (bootstrapped with V = 2), terminated at t = 1 (V ignored).
    expected = torch.tensor([[2.486048, 1.8], [2.0084, 1.0], [1.22, 2.45]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_gae_rejects_mismatched_shapes():
    a = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="share"):
        gae(a, a, torch.zeros(3, 1), a.bool(), a.bool(), 0.9, 0.9)


def _batch(system, count=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = system.x_min + (system.x_max - system.x_min) * torch.rand(count, system.n, generator=g)
    u = system.u_base.expand(count, system.m).clone()
    return Observation(x, x + 0.1, u, torch.rand(count, 1, generator=g))


def test_ppo_losses_on_a_hand_made_batch():
    car = make_system("car")
    torch.manual_seed(0)
    policy, critic = GaussianPolicy(PolicyConfig("car"), car), Critic(car)
    obs = _batch(car)
    # One seed (S = 1) of 64 samples whose actions are the policy's mean.
    with torch.no_grad():
        mean = policy.mean(*obs).unsqueeze(0)
        log_std = policy.std().log().unsqueeze(0)
        logp = (-log_std - 0.5 * math.log(2 * math.pi)).sum().expand(1, 64)
        values = critic(obs).unsqueeze(0)
    adv = torch.linspace(-1, 1, 64).unsqueeze(0)
    same = ppo_losses(mean, log_std, values, mean, logp, adv, values + 1, clip=0.2)
    torch.testing.assert_close(same.policy, -adv.mean(1))
    torch.testing.assert_close(same.value, torch.tensor([0.5]))
    assert float(same.approx_kl) == pytest.approx(0.0, abs=1e-6)
    assert float(same.clip_fraction) == 0.0
    expected_entropy = (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(1)
    torch.testing.assert_close(same.entropy, expected_entropy)
    # Old probabilities half the new ones: ratio 2, clipped to 1.2 for positive advantages only.
    doubled = ppo_losses(mean, log_std, values, mean, logp - math.log(2), adv, values, clip=0.2)
    expected = -torch.where(adv > 0, 1.2 * adv, 2.0 * adv).mean(1)
    torch.testing.assert_close(doubled.policy, expected)
    assert float(doubled.clip_fraction) == 1.0
    assert float(doubled.approx_kl) == pytest.approx(1 - math.log(2), rel=1e-5)


def test_collect_fills_the_buffer_reproducibly():
    car = make_system("car")
    torch.manual_seed(0)
    policy = GaussianPolicy(PolicyConfig("car"), car)

    def run():
        env = TrackingEnv(car, 8)
        env.reset(3)
        return collect(
            env, [policy], RolloutBuffer(20, 8, 4, 2), [torch.Generator().manual_seed(1)]
        )

    a, b = run(), run()
    assert a.actions.shape == (20, 8, 2) and a.steps == 160
    torch.testing.assert_close(a.rewards, b.rewards)
    # The first stored observation is the state the environment was reset to.
    env = TrackingEnv(car, 8)
    torch.testing.assert_close(a.obs.x[0], env.reset(3).x)


def test_ppo_update_improves_the_surrogate_and_respects_the_kl_stop():
    car = make_system("car")
    torch.manual_seed(0)
    config = PPOConfig(num_envs=16, rollout_steps=16, minibatch_size=64, epochs=4)
    ppo = PPO(GaussianPolicy(PolicyConfig("car"), car), Critic(car), config)
    env = TrackingEnv(car, 16)
    env.reset(0)
    rollout = collect(env, [ppo.policy], RolloutBuffer(16, 16, 4, 2), [torch.Generator()])
    stats = ppo.update(rollout, torch.Generator().manual_seed(0))
    assert stats["minibatch_steps"] >= 1
    assert stats["approx_kl"] <= config.target_kl or stats["kl_stopped"] == 1.0
    strict = PPO(ppo.policy, ppo.critic, PPOConfig(target_kl=1e-12, minibatch_size=64))
    stats = strict.update(rollout, torch.Generator().manual_seed(0))
    assert stats["kl_stopped"] == 1.0


def test_ppo_config_names_the_bad_field():
    with pytest.raises(ValueError, match=r"ppo\.num_envs"):
        PPOConfig(num_envs=0)
    with pytest.raises(ValueError, match=r"ppo\.gamma"):
        PPOConfig(gamma=1.5)
    # 64 × 256 = 16 384 transitions: minibatches of 1 000 would leave 384 out of every epoch.
    with pytest.raises(ValueError, match=r"ppo\.minibatch_size=1000 .* the last 384"):
        PPOConfig(num_envs=64, rollout_steps=256, minibatch_size=1000).check_minibatches()
    with pytest.raises(ValueError, match="at least 2 transitions"):
        PPOConfig(num_envs=1, rollout_steps=8, minibatch_size=1).check_minibatches()
    PPOConfig(num_envs=4, rollout_steps=8, minibatch_size=4096).check_minibatches()  # capped
    # Checked for the algorithms that update with PPO, not for those that only collect.
    from cac.algos.presets import preset_config

    uneven = {"ppo.num_envs": 10}
    for algo in ("ppo", "cac", "cac-fixed-metric"):
        with pytest.raises(ValueError, match="does not divide"):
            preset_config(algo, "car", "quick", **uneven)
    for algo in ("c3m", "lqr"):
        assert preset_config(algo, "car", "quick", **uneven).ppo.num_envs == 10


def test_encoder_scales_by_the_boxes_and_wraps_angles():
    bot = make_system("turtlebot")
    enc = ObservationEncoder(bot)
    x = torch.tensor([[-2.5, 0.0, 0.1]])
    x_ref = torch.tensor([[-2.5, 0.0, 2 * math.pi - 0.1]])
    features = enc(x, x_ref, torch.tensor([[0.11, 0.0]]), torch.zeros(1, 1))
    assert features.shape == (1, enc.features) == (1, 3 * 3 + 2 + 1)
    e_theta = features[0, 8] * enc.e_scale[2]
    assert float(e_theta) == pytest.approx(0.2, abs=1e-5)
    torch.testing.assert_close(features[0, :2], torch.zeros(2))


def test_policy_checkpoint_round_trip_and_errors(tmp_path):
    car = make_system("car")
    policy = GaussianPolicy(PolicyConfig("car", init_std=0.2), car)
    with torch.no_grad():
        policy.net[-1].bias.fill_(0.3)
    save_policy(tmp_path / "p.pt", policy)
    loaded = load_policy(tmp_path / "p.pt")
    obs = _batch(car, 5)
    torch.testing.assert_close(PolicyController(loaded)(obs), PolicyController(policy)(obs))
    torch.testing.assert_close(loaded.std(), policy.std())
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00junk")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_policy(tmp_path / "junk.pt")
    payload = torch.load(tmp_path / "p.pt", weights_only=True)
    payload["config"]["system"] = "pvtol"
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="do not match"):
        load_policy(tmp_path / "mismatch.pt")


def test_environment_state_round_trip_continues_identically():
    car = make_system("car")
    env = TrackingEnv(car, 6, reference_pool=4)
    env.reset(5)
    for _ in range(250):  # past the first automatic resets
        env.step(torch.zeros(6, 2))
    saved = env.state_dict()
    torch.save(saved, "/dev/null")
    copy = TrackingEnv(car, 6, reference_pool=4)
    copy.load_state_dict(saved)
    for _ in range(300):
        a, b = env.step(torch.full((6, 2), 0.1)), copy.step(torch.full((6, 2), 0.1))
    torch.testing.assert_close(a.obs.x, b.obs.x)
    torch.testing.assert_close(a.reward, b.reward)
    with pytest.raises(ValueError, match="saved environment"):
        TrackingEnv(car, 3).load_state_dict(saved)


def test_environment_state_saves_its_reference_pool_as_the_draw():
    """A sampled pool is saved as its generator state, not as ~5 MB of tensors, and drawn again
    on loading; a state with the tensors (a given pool, an older checkpoint) still loads."""
    car = make_system("car")
    env = TrackingEnv(car, 4)
    env.reset(3)
    for _ in range(120):
        env.step(torch.zeros(4, 2))
    saved = env.state_dict()
    assert set(saved["bank"]) == {"draw", "size", "sums"}
    copy = TrackingEnv(car, 4)
    copy.load_state_dict(saved)
    assert copy.bank is not None and env.bank is not None
    assert torch.equal(copy.bank.x, env.bank.x) and torch.equal(copy.bank.u, env.bank.u)
    assert copy.state_dict()["bank"]["draw"].equal(saved["bank"]["draw"])  # saved again alike
    whole = dict(saved, bank={"x": env.bank.x, "u": env.bank.u, "length": env.bank.length})
    older = TrackingEnv(car, 4)
    older.load_state_dict(whole)
    for _ in range(200):
        a, b, c = (e.step(torch.full((4, 2), 0.1)) for e in (env, copy, older))
    torch.testing.assert_close(a.obs.x, b.obs.x, rtol=0, atol=0)
    torch.testing.assert_close(a.obs.x, c.obs.x, rtol=0, atol=0)
    with pytest.raises(ValueError, match="drew a pool of 1024 references, this one draws 8"):
        TrackingEnv(car, 4, reference_pool=8).load_state_dict(saved)
    with pytest.raises(ValueError, match="this one was given its own"):
        TrackingEnv(car, 4, references=env.bank).load_state_dict(saved)
    altered = dict(saved, bank=dict(saved["bank"], sums=saved["bank"]["sums"] + 1e-9))
    with pytest.warns(UserWarning, match="differs from the saved run's"):
        TrackingEnv(car, 4).load_state_dict(altered)
