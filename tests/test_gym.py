import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cac  # noqa: F401  (registers the ids)
from cac.sim.registration import GYM_IDS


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
