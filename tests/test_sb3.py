"""The Stable-Baselines3 adapter: SB3's VecEnv contract, the simulator's numbers, PPO end to end."""

import importlib
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from cac.eval.banks import make_bank
from cac.eval.harness import evaluate
from cac.sim.tracking import TrackingEnv
from cac.systems import make_system


@pytest.fixture(scope="module")
def sb3():
    pytest.importorskip("stable_baselines3")
    return importlib.import_module("cac.integrations.sb3")


@pytest.fixture(scope="module")
def trained(sb3):
    """PPO on 16 Car environments for 3072 steps (three rollouts of 64 steps)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    torch.manual_seed(0)
    venv = VecMonitor(sb3.TrackingVecEnv("car", num_envs=16, seed=0))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=2, seed=0, device="cpu")
    return model.learn(total_timesteps=3072)


def test_a_missing_sb3_names_the_extra(monkeypatch):
    # Hide every stable_baselines3 module, so that importing the adapter finds none.
    for name in [m for m in sys.modules if m.split(".")[0] == "stable_baselines3"]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.delitem(sys.modules, "cac.integrations.sb3", raising=False)
    with pytest.raises(ImportError, match=r'pip install "contraction-actor-critic\[sb3\]"'):
        importlib.import_module("cac.integrations.sb3")


def test_observations_are_flat_x_xref_uref_t(sb3):
    system = make_system("pvtol")
    space = sb3.flat_observation_space(system)
    assert space.shape == (2 * system.n + system.m + 1,) and space.dtype == np.float32
    venv = sb3.TrackingVecEnv(system, num_envs=4, seed=1)
    obs = venv.reset()
    expected = TrackingEnv(system, 4).reset(1)
    n, m = system.n, system.m
    np.testing.assert_array_equal(obs[:, :n], expected.x.numpy())
    np.testing.assert_array_equal(obs[:, n : 2 * n], expected.x_ref.numpy())
    np.testing.assert_array_equal(obs[:, 2 * n : 2 * n + m], expected.u_ref.numpy())
    np.testing.assert_array_equal(obs[:, -1:], expected.t.numpy())


def test_vec_env_steps_the_simulator_unchanged(sb3):
    system = make_system("car")
    venv = sb3.TrackingVecEnv(system, num_envs=8, seed=5)
    sim = TrackingEnv(system, 8)
    np.testing.assert_array_equal(venv.reset(), sb3.flatten(sim.reset(5)).numpy())
    actions = np.random.default_rng(0).uniform(-1, 1, (300, 8, 2)).astype(np.float32)
    ends = 0
    for action in actions:
        obs, reward, done, infos = venv.step(action)
        out = sim.step(torch.as_tensor(action))
        np.testing.assert_array_equal(obs, sb3.flatten(out.obs).numpy())
        np.testing.assert_array_equal(reward, out.reward.numpy())
        np.testing.assert_array_equal(done, (out.terminated | out.truncated).numpy())
        final = sb3.flatten(out.final_obs).numpy()
        for i, info in enumerate(infos):
            assert info["TimeLimit.truncated"] == bool(out.truncated[i])
            if done[i]:
                np.testing.assert_array_equal(info["terminal_observation"], final[i])
                ends += 1
            else:
                assert "terminal_observation" not in info
    assert ends >= 8


def test_vec_env_keeps_the_sb3_contract_under_its_wrappers(sb3):
    from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor, VecNormalize

    system = make_system("car")
    base = sb3.TrackingVecEnv(system, num_envs=8, seed=2)
    venv = VecNormalize(VecMonitor(VecCheckNan(base, raise_exception=True)))
    venv.action_space.seed(0)
    obs = venv.reset()
    assert obs.shape == (8, 2 * system.n + system.m + 1) and obs.dtype == np.float32
    episodes = 0
    for _ in range(300):
        obs, reward, done, infos = venv.step(np.stack([venv.action_space.sample()] * 8))
        assert reward.shape == (8,) and done.dtype == bool and len(infos) == 8
        for i in np.flatnonzero(done):
            terminal = infos[i]["terminal_observation"]  # VecNormalize normalises it too
            assert terminal.shape == obs.shape[1:] and np.isfinite(terminal).all()
            # VecMonitor counted the episode's steps: t = k / L_max of its last observation.
            raw_t = venv.unnormalize_obs(terminal)[-1]
            assert infos[i]["episode"]["l"] == round(float(raw_t) * system.spec.steps)
            episodes += 1
    assert episodes >= 8


def test_unnormalised_observations_lie_in_the_space(sb3):
    venv = sb3.TrackingVecEnv("pvtol", num_envs=16, seed=3)
    rng = np.random.default_rng(0)
    obs = venv.reset()
    for _ in range(200):
        assert all(venv.observation_space.contains(row) for row in obs)
        obs, _, done, infos = venv.step(rng.uniform(-1, 1, (16, 2)).astype(np.float32))
        for i in np.flatnonzero(done):
            assert venv.observation_space.contains(infos[i]["terminal_observation"])


def test_seeding_repeats_and_separates(sb3):
    def first_steps(venv):
        obs = [venv.reset()]
        obs += [venv.step(np.zeros((4, 2), np.float32))[0] for _ in range(3)]
        return np.stack(obs)

    by_init = first_steps(sb3.TrackingVecEnv("car", num_envs=4, seed=7))
    venv = sb3.TrackingVecEnv("car", num_envs=4)
    assert venv.seed(7) == [7, 8, 9, 10]
    np.testing.assert_array_equal(first_steps(venv), by_init)
    venv.seed(8)
    assert not np.array_equal(first_steps(venv), by_init)
    # An unseeded reset draws a fresh seed, as SB3's own VecEnvs do.
    assert not np.array_equal(
        sb3.TrackingVecEnv("car", 4).reset(), sb3.TrackingVecEnv("car", 4).reset()
    )


def test_attribute_api_acts_on_the_batch(sb3):
    from stable_baselines3.common.monitor import Monitor

    venv = sb3.TrackingVecEnv("car", num_envs=4, seed=0)
    assert venv.get_attr("system") == [venv.system] * 4
    assert len(venv.get_attr("num_envs", indices=[0, 2])) == 2
    assert venv.has_attr("render_mode") and not venv.has_attr("no_such_attribute")
    assert venv.env_is_wrapped(Monitor) == [False] * 4
    assert venv.env_method("seed", 11, indices=1) == [[11, 12, 13, 14]]
    venv.set_attr("label", "mine")
    assert venv.get_attr("label", indices=3) == ["mine"]
    with pytest.raises(ValueError, match="share 'label'; set it on all 4"):
        venv.set_attr("label", "theirs", indices=[0])
    with pytest.raises(IndexError, match=r"indices \[4\] outside \[0, 4\)"):
        venv.get_attr("system", indices=[4])
    venv.set_options({"x0": 1})
    with pytest.raises(ValueError, match="no reset options"):
        venv.reset()


def test_sb3_env_checker_passes_on_the_gym_env(sb3):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        # SB3 advises a [-1, 1] action box; δu spans U's width on purpose.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized")
        check_env(gym.make("cac/Car-v0").unwrapped, warn=True)


def test_ppo_trains_and_is_scored_on_the_test_bank(sb3, trained):
    system = make_system("car")
    assert trained.num_timesteps == 3072
    controller = sb3.sb3_controller(trained)
    bank = make_bank(system, "test")
    result = evaluate(system, controller, bank)
    assert np.isfinite(result.mauc_mean) and len(result.episodes) == bank.episodes
    # The policy acts: its corrections are not the open loop's zeros, and they are repeatable.
    env = TrackingEnv(system, bank.episodes, references=bank.references, autoreset=False)
    delta_u = controller(env.reset_to(bank.ref_index, bank.x_err))
    assert delta_u.shape == (bank.episodes, system.m) and delta_u.abs().max() > 0
    assert evaluate(system, controller, bank).mauc_mean == result.mauc_mean


def test_a_model_trained_under_vec_normalize_is_given_normalised_observations(sb3):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    venv = VecNormalize(VecMonitor(sb3.TrackingVecEnv("car", num_envs=4, seed=0)))
    venv.reset()
    for _ in range(20):  # statistics far from the identity's
        venv.step(np.zeros((4, 2), dtype=np.float32))
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=32, seed=0, device="cpu")
    obs = TrackingEnv(make_system("car"), 3).reset(0)
    flat = sb3._numpy(sb3.flatten(obs))
    expected, _ = model.predict(venv.normalize_obs(flat), deterministic=True)
    raw, _ = model.predict(flat, deterministic=True)
    assert not np.allclose(expected, raw)
    controller = sb3.sb3_controller(model)
    before = venv.obs_rms.mean.copy()
    assert np.allclose(controller(obs).numpy(), expected)
    assert np.array_equal(venv.obs_rms.mean, before)  # scoring never updates the statistics
    # A model loaded without its environment takes the wrapper by name.
    named = sb3.sb3_controller(model.policy, "car", normalize=venv)
    assert np.allclose(named(obs).numpy(), expected)


def test_controller_needs_the_model_of_its_system(sb3, trained):
    with pytest.raises(ValueError, match=r"observes shape \(11,\), but a pvtol observation"):
        sb3.sb3_controller(trained, "pvtol")
    with pytest.raises(ValueError, match="name the system"):
        sb3.sb3_controller(trained.policy)
    # The policy alone works once the system is named.
    obs = TrackingEnv(make_system("car"), 3).reset(0)
    assert sb3.sb3_controller(trained.policy, "car")(obs).shape == (3, 2)
