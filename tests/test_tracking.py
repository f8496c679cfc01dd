import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import cac  # noqa: F401  (registers the gymnasium ids)
from cac.sim.references import sample_references
from cac.sim.rewards import MetricReward, metric_reward_from, tracking_reward
from cac.sim.tracking import MAX_SEED, TrackingEnv, check_seed
from cac.systems import make_system


def _slow_episode(system, x_ref, u_ref, length, x0, delta_u):
    """Per-sample reference of SPEC §2, in plain Python floats and one state at a time."""
    lo_u, hi_u = system.u_min.tolist(), system.u_max.tolist()
    lo_x, hi_x = system.x_min.tolist(), system.x_max.tolist()
    x, out = [float(v) for v in x0], []
    for k in range(int(length)):
        u = [
            min(max(float(u_ref[k, j] + delta_u[k, j]), lo_u[j]), hi_u[j]) for j in range(system.m)
        ]
        xt = torch.tensor([x], dtype=torch.float64)
        ut = torch.tensor([u], dtype=torch.float64)
        xdot = (system.f(xt)[0] + system.B(xt)[0] @ ut[0]).tolist()
        nxt = [x[i] + system.dt * xdot[i] for i in range(system.n)]
        terminated = any(nxt[i] <= lo_x[i] or nxt[i] >= hi_x[i] for i in system.spec.position_idx)
        for i in range(system.n):
            if i in system.spec.wrapped_idx:
                nxt[i] = nxt[i] % (2 * math.pi)
            nxt[i] = min(max(nxt[i], lo_x[i]), hi_x[i])
        err = system.state_error(torch.tensor([nxt]), x_ref[k + 1 : k + 2])[0]
        reward = 1.0 / (1.0 + float(err.norm()))
        truncated = (k + 1 == length) and not terminated
        out.append((nxt, u, reward, terminated, truncated))
        x = nxt
        if terminated or truncated:
            break
    return out


def test_batched_simulator_matches_per_sample_loop(system):
    g = torch.Generator().manual_seed(0)
    bank = sample_references(system, 4, g)
    N, steps = 8, 40
    env = TrackingEnv(system, N, references=bank, autoreset=False)
    ref = torch.arange(N) % 4
    x_err = 0.5 * (system.xe_max - system.xe_min) * (torch.rand(N, system.n, generator=g) - 0.5)
    obs = env.reset_to(ref, x_err)
    delta_u = 0.5 * torch.randn(steps, N, system.m, generator=g)
    fast, alive = [], torch.ones(N, dtype=torch.bool)
    for k in range(steps):
        out = env.step(delta_u[k])
        fast.append(out)
        alive_k = alive.clone()
        alive &= ~(out.terminated | out.truncated)
        if not bool(alive_k.any()):
            break
    for e in range(N):
        slow = _slow_episode(
            system,
            bank.x[ref[e]],
            bank.u[ref[e]],
            min(int(bank.length[ref[e]]), steps),
            obs.x[e],
            delta_u[:, e],
        )
        for k, (x, u, reward, terminated, truncated) in enumerate(slow):
            f = fast[k]
            torch.testing.assert_close(f.final_obs.x[e], torch.tensor(x), atol=2e-5, rtol=1e-5)
            torch.testing.assert_close(f.u[e], torch.tensor(u), atol=1e-6, rtol=1e-6)
            assert float(f.reward[e]) == pytest.approx(reward, abs=2e-5)
            assert bool(f.terminated[e]) == terminated
            if k + 1 < steps:
                assert bool(f.truncated[e]) == truncated


def _car_env(x_ref0, u=(0.0, 0.0), steps=10, N=1):
    car = make_system("car")
    u_ref = torch.tensor(u).expand(N, steps, 2).contiguous()
    from cac.sim.references import rollout_references

    bank = rollout_references(car, torch.tensor([x_ref0] * N), u_ref)
    return TrackingEnv(car, N, references=bank, autoreset=False)


def test_applied_control_is_clipped_to_U():
    env = _car_env([0.0, 0.0, 0.0, 1.5])
    env.reset_to(torch.zeros(1, dtype=torch.long), torch.zeros(1, 4))
    out = env.step(torch.tensor([[100.0, -100.0]]))
    torch.testing.assert_close(out.u, torch.tensor([[3.0, -3.0]]))
    # θ and v moved by dt·u with the clipped u, v then clipped to its box [1, 2].
    torch.testing.assert_close(out.final_obs.x[0, 2:], torch.tensor([0.09, 1.41]))


def test_order_terminate_then_clip_then_score():
    env = _car_env([4.0, 0.0, 0.0, 1.5], steps=40)
    env.reset_to(torch.zeros(1, dtype=torch.long), torch.tensor([[0.98, 0.0, 0.0, 0.5]]))
    out = env.step(torch.zeros(1, 2))  # p_x: 4.98 + 0.03·2.0 = 5.04 ≥ 5: terminated
    assert bool(out.terminated[0]) and not bool(out.truncated[0])
    x = out.final_obs.x[0]
    assert float(x[0]) == 5.0  # clipped to X after the termination test
    x_ref1 = torch.tensor([4.0 + 0.03 * 1.5, 0.0, 0.0, 1.5])
    torch.testing.assert_close(out.final_obs.x_ref[0], x_ref1)
    torch.testing.assert_close(out.error[0], x - x_ref1)  # scored on the clipped state
    assert float(out.reward[0]) == pytest.approx(1 / (1 + float((x - x_ref1).norm())))


def test_non_position_coordinate_is_clipped_without_termination():
    env = _car_env([0.0, 0.0, 0.0, 1.5])
    env.reset_to(torch.zeros(1, dtype=torch.long), torch.tensor([[0.0, 0.0, 0.0, 0.5]]))
    out = env.step(torch.tensor([[0.0, 3.0]]))  # v = 2.0 + 0.09 > 2: clipped, not terminal
    assert not bool(out.terminated[0])
    assert float(out.final_obs.x[0, 3]) == 2.0


def test_truncation_at_the_end_of_the_reference():
    env = _car_env([0.0, 0.0, 0.0, 1.5], steps=5)
    env.reset_to(torch.zeros(1, dtype=torch.long), torch.zeros(1, 4))
    flags = [env.step(torch.zeros(1, 2)) for _ in range(5)]
    assert [bool(f.truncated[0]) for f in flags] == [False] * 4 + [True]
    assert not any(bool(f.terminated[0]) for f in flags)
    # Open loop from x₀ = x*₀: the reference is tracked exactly (feedforward added once).
    assert all(float(f.error.abs().max()) == 0.0 for f in flags)


def test_observation_fields_share_the_step_index():
    system = make_system("pvtol")
    env = TrackingEnv(system, 16, reference_pool=8)
    obs = env.reset(3)
    for _ in range(7):
        ref, k = env.state.ref, env.state.k
        torch.testing.assert_close(obs.x_ref, env.bank.x[ref, k])
        torch.testing.assert_close(obs.u_ref, env.bank.u[ref, k])
        torch.testing.assert_close(obs.t[:, 0], k.float() / system.spec.steps)
        torch.testing.assert_close(obs.x, env.state.x)
        obs = env.step(0.1 * torch.ones(16, 2)).obs


def test_autoreset_starts_new_episodes_and_keeps_final_observation():
    env = _car_env([4.9, 0.0, 0.0, 1.5], steps=50, N=4)
    env.autoreset = True
    env.reset(0)
    for _ in range(60):
        out = env.step(torch.zeros(4, 2))
        done = out.terminated | out.truncated
        if bool(done.any()):
            break
    assert bool(done.any())
    assert bool((env.state.k[done] == 0).all()) and bool((out.obs.t[done] == 0).all())
    # The final observation is the state the step reached (at the x = 5 wall) ...
    assert bool((out.final_obs.x[done, 0] == 5.0).all())
    # ... the new one starts at x*₀ + xₑ₀ with xₑ₀ in Xₑ.
    start_err = out.obs.x[done] - env.bank.x[env.state.ref[done], 0]
    assert bool((start_err.abs() <= 1.0 + 1e-6).all())
    torch.testing.assert_close(out.obs.x_ref[done], env.bank.x[env.state.ref[done], 0])


def test_initial_state_is_not_clipped():
    car = make_system("car")
    env = TrackingEnv(car, 2000, reference_pool=16)
    obs = env.reset(0)
    v = obs.x[:, car.V]
    assert float(v.min()) < 1.0 and float(v.max()) > 2.0  # v*₀ = 1.5, xₑ ~ U(±1)
    err = obs.x - obs.x_ref
    assert bool((err >= car.xe_min - 1e-6).all()) and bool((err <= car.xe_max + 1e-6).all())


def test_same_seed_same_rollout():
    def run(seed):
        env = TrackingEnv(make_system("neurallander"), 32, reference_pool=16)
        obs, xs = env.reset(seed), []
        for _ in range(150):  # long enough to include resets
            out = env.step(0.2 * torch.sin(obs.x[:, :3]))
            obs = out.obs
            xs.append(obs.x)
        return torch.stack(xs)

    assert torch.equal(run(11), run(11))
    assert not torch.equal(run(11), run(12))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action_raises_and_changes_nothing(bad):
    env = TrackingEnv(make_system("car"), 8, reference_pool=4)
    env.reset(0)
    before = env.state
    du = torch.zeros(8, 2)
    du[5, 1] = bad
    with pytest.raises(ValueError, match=r"not finite in environment\(s\) \[5\]"):
        env.step(du)
    assert env.state is before and bool(torch.isfinite(env.state.x).all())
    env.step(torch.zeros(8, 2))  # the batch carries on


def test_wrong_action_shape_raises():
    env = TrackingEnv(make_system("car"), 8, reference_pool=4)
    env.reset(0)
    with pytest.raises(ValueError, match=r"shape \(8, 2\), got \(8, 3\)"):
        env.step(torch.zeros(8, 3))


def test_step_before_reset_and_bad_seed():
    env = TrackingEnv(make_system("car"), 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="seed must be an integer"):
        env.reset(-1)
    with pytest.raises(ValueError, match="seed must be an integer"):
        check_seed(MAX_SEED + 1)


def test_turtlebot_heading_stays_wrapped():
    tb = make_system("turtlebot")
    env = TrackingEnv(tb, 64, reference_pool=8)
    env.reset(0)
    for _ in range(100):
        out = env.step(torch.tensor([[0.0, 1.8]]).expand(64, 2))
        theta = out.final_obs.x[:, 2]
        assert bool((theta >= 0).all()) and bool((theta <= 2 * math.pi).all())
        assert bool((out.error[:, 2].abs() <= math.pi + 1e-6).all())


def test_rewards_closed_form():
    e = torch.tensor([[3.0, 4.0], [0.0, 0.0]])
    torch.testing.assert_close(tracking_reward(e, e), torch.tensor([1 / 6, 1.0]))
    M = torch.tensor([[2.0, 0.0], [0.0, 0.5]]).expand(2, 2, 2)
    torch.testing.assert_close(metric_reward_from(e, M), torch.tensor([1 / (1 + 18 + 8), 1.0]))
    reward = MetricReward(lambda x: torch.eye(2).expand(x.shape[0], 2, 2))
    torch.testing.assert_close(reward(e, e), torch.tensor([1 / 26, 1.0]))


def test_gym_env_refuses_a_step_after_the_episode_ended():
    env = gym.make("cac/Car-v0")
    zero = np.zeros(2, np.float32)
    for seed in (0, 1):  # and again after a reset
        obs, _ = env.reset(seed=seed)
        for _ in range(1000):
            obs, _, terminated, truncated, _ = env.step(zero)
            if terminated or truncated:
                break
        assert (terminated or truncated) and obs["t"][0] <= 1
        with pytest.raises(RuntimeError, match=r"^episode is over; call reset\(\)$"):
            env.step(zero)
    env.close()


def test_batched_env_without_autoreset_steps_finished_episodes_for_evaluation():
    env = _car_env([0.0, 0.0, 0.0, 1.5], steps=3, N=2)
    env.reset_to(torch.zeros(2, dtype=torch.long), torch.zeros(2, 4))
    for _ in range(3):
        out = env.step(torch.zeros(2, 2))
    assert bool(out.truncated.all())
    out = env.step(torch.zeros(2, 2))  # past the end: the harness masks such steps
    assert bool((out.obs.t > 1).all())
    torch.testing.assert_close(out.obs.x_ref, env.bank.x[env.state.ref, -1])
