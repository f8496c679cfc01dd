import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import (
    FlattenObservation,
    NormalizeObservation,
    RecordEpisodeStatistics,
)

import cac  # noqa: F401  (registers the ids)
from cac.sim.gym_env import TrackingVectorEnv
from cac.sim.registration import GYM_IDS
from cac.sim.tracking import TrackingEnv
from cac.systems import make_system


@pytest.mark.parametrize("env_id", list(GYM_IDS.values()))
def test_env_checker_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"x", "x_ref", "u_ref", "t"}
    env.close()


def test_episode_ends_with_termination_or_truncation():
    env = gym.make("cac/Car-v0")
    env.reset(seed=0)
    for _ in range(201):
        _, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert 0 < reward <= 1 and "tracking_error" in info
        if terminated or truncated:
            break
    assert terminated or truncated


def test_vector_env_autoresets_in_the_same_step():
    envs = gym.make_vec("cac/PVTOL-v0", num_envs=16, vectorization_mode="vector_entry_point")
    obs, _ = envs.reset(seed=1)
    assert obs["x"].shape == (16, 6) and obs["t"].shape == (16, 1)
    saw_reset = False
    for _ in range(200):
        obs, reward, terminated, truncated, infos = envs.step(np.zeros((16, 2), np.float32))
        assert reward.shape == (16,)
        done = terminated | truncated
        np.testing.assert_array_equal(infos["_final_obs"], done)
        if done.any():
            saw_reset = True
            assert np.all(obs["t"][done] == 0)
            assert np.all(infos["final_obs"]["t"][done] > 0)
    assert saw_reset
    envs.close()


def _vector(env_id, num_envs, mode):
    return gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode=mode
    )


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP, "NextStep"])
def test_vector_env_advertises_its_autoreset_mode(mode):
    envs = _vector("cac/Car-v0", 2, mode)
    assert envs.metadata["autoreset_mode"] is AutoresetMode(mode)
    # The class default stays SAME_STEP: an instance in another mode does not change it.
    assert TrackingVectorEnv.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


@pytest.mark.parametrize("mode", [AutoresetMode.DISABLED, "next-step"])
def test_vector_env_refuses_an_autoreset_mode_it_does_not_offer(mode):
    with pytest.raises(ValueError, match="autoreset_mode must be one of SameStep, NextStep"):
        TrackingVectorEnv(2, "car", autoreset_mode=mode)


def test_same_step_is_the_simulator_unchanged():
    envs = gym.make_vec("cac/Car-v0", num_envs=8, vectorization_mode="vector_entry_point")
    sim = TrackingEnv(make_system("car"), 8)
    obs, _ = envs.reset(seed=5)
    expected = sim.reset(5)
    actions = np.random.default_rng(0).uniform(-1, 1, (150, 8, 2)).astype(np.float32)
    for action in actions:
        np.testing.assert_array_equal(obs["x"], expected.x.numpy())
        np.testing.assert_array_equal(obs["t"], expected.t.numpy())
        obs, reward, terminated, _, infos = envs.step(action)
        out = sim.step(torch.as_tensor(action))
        np.testing.assert_array_equal(reward, out.reward.numpy())
        np.testing.assert_array_equal(terminated, out.terminated.numpy())
        np.testing.assert_array_equal(infos["final_obs"]["x"], out.final_obs.x.numpy())
        expected = out.obs


def test_next_step_resets_in_the_step_after_the_end():
    # One environment in each mode, same seed, same actions: NEXT_STEP is SAME_STEP with one
    # step inserted after each end, which returns the reset observation with reward 0.
    same = _vector("cac/Car-v0", 1, AutoresetMode.SAME_STEP)
    nxt = _vector("cac/Car-v0", 1, AutoresetMode.NEXT_STEP)
    s_obs, _ = same.reset(seed=2)
    n_obs, _ = nxt.reset(seed=2)
    actions = np.random.default_rng(1).uniform(-0.5, 0.5, (400, 1, 2)).astype(np.float32)
    max_steps = make_system("car").spec.steps
    ends, k = 0, 0
    for action in actions:
        _assert_obs_equal(n_obs, s_obs)
        s_obs, s_rew, s_term, s_trunc, s_info = same.step(action)
        n_obs, n_rew, n_term, n_trunc, _ = nxt.step(action)
        k += 1
        assert n_rew[0] == s_rew[0] and n_term[0] == s_term[0] and n_trunc[0] == s_trunc[0]
        if not (s_term[0] or s_trunc[0]):
            _assert_obs_equal(n_obs, s_obs)
            continue
        # The episode ended at step k: NEXT_STEP returns its last observation...
        _assert_obs_equal(n_obs, s_info["final_obs"])
        assert n_obs["t"][0, 0] == np.float32(k / max_steps)
        # ...and the next step, whatever its action, the first one of the new episode.
        n_obs, n_rew, n_term, n_trunc, _ = nxt.step(np.full((1, 2), np.nan, np.float32))
        _assert_obs_equal(n_obs, s_obs)
        assert n_obs["t"][0, 0] == 0 and n_rew[0] == 0 and not (n_term[0] or n_trunc[0])
        ends, k = ends + 1, 0
    assert ends >= 2


def _assert_obs_equal(a, b):
    for key in ("x", "x_ref", "u_ref", "t"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_next_step_holds_each_reset_environment_one_step():
    envs = _vector("cac/PVTOL-v0", 8, AutoresetMode.NEXT_STEP)
    max_steps = make_system("pvtol").spec.steps
    obs, _ = envs.reset(seed=4)
    done = np.zeros(8, dtype=bool)
    resets = 0
    for _ in range(300):
        t_before = obs["t"][:, 0].copy()
        obs, reward, terminated, truncated, infos = envs.step(np.zeros((8, 2), np.float32))
        assert infos == {}
        t = obs["t"][:, 0]
        # A reset step: t = 0, reward 0, no end; every other step advances t by 1/L_max.
        np.testing.assert_array_equal(t[done], 0)
        np.testing.assert_array_equal(reward[done], 0)
        assert not (terminated[done] | truncated[done]).any()
        np.testing.assert_allclose(t[~done], t_before[~done] + 1 / max_steps, rtol=1e-5)
        resets += int(done.sum())
        done = terminated | truncated
    assert resets > 8


def test_gymnasium_vector_wrappers_need_next_step():
    with pytest.raises(ValueError, match="NEXT_STEP or DISABLED"):
        FlattenObservation(_vector("cac/Car-v0", 2, AutoresetMode.SAME_STEP))


def test_gymnasium_vector_wrappers_work_with_next_step():
    system = make_system("car")
    envs = _vector("cac/Car-v0", 4, AutoresetMode.NEXT_STEP)
    flat = FlattenObservation(envs)
    normalised = NormalizeObservation(flat)
    stats = RecordEpisodeStatistics(normalised)
    obs, _ = stats.reset(seed=0)
    width = 2 * system.n + system.m + 1
    assert flat.single_observation_space.shape == (width,) and obs.shape == (4, width)
    returns, lengths, episodes = np.zeros(4), np.zeros(4, dtype=int), 0
    done = np.zeros(4, dtype=bool)
    for _ in range(400):
        obs, reward, terminated, truncated, infos = stats.step(np.zeros((4, 2), np.float32))
        assert obs.shape == (4, width) and np.isfinite(obs).all()
        returns, lengths = np.where(done, 0, returns + reward), np.where(done, 0, lengths + 1)
        done = terminated | truncated
        if done.any():
            # Episode statistics count the episode's own steps, not the reset step after it.
            np.testing.assert_allclose(infos["episode"]["r"][done], returns[done], rtol=1e-5)
            np.testing.assert_array_equal(infos["episode"]["l"][done], lengths[done])
            episodes += int(done.sum())
    assert episodes >= 4
    # Every step, reset steps included, updated the running statistics.
    assert normalised.obs_rms.count == pytest.approx(4 * 401, abs=1)
