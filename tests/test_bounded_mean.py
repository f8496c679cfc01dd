"""A policy whose mean command is squashed into U (``ppo.bound_mean``): the closed form, the
stacked learner's three paths to μ and K, and the option's way from the config to the file."""

import pytest
import torch
from torch.func import jacrev, vmap

from cac.algos.config import TrainConfig, from_dict, to_dict
from cac.algos.presets import preset_config
from cac.algos.registry import algorithm_class
from cac.models.policy import Critic, GaussianPolicy, PolicyConfig, load_policy, save_policy
from cac.rl.stack import LearnerStack
from cac.sim.tracking import Observation
from cac.systems import make_system


def _observations(system, count=48, seed=0):
    """States in X, references near them, u* spread over the whole of U (bounds included)."""
    g = torch.Generator().manual_seed(seed)
    x = system.x_min + (system.x_max - system.x_min) * torch.rand(count, system.n, generator=g)
    x_ref = x + 0.05 * torch.randn(count, system.n, generator=g)
    u_ref = system.u_min + (system.u_max - system.u_min) * torch.rand(count, system.m, generator=g)
    u_ref[0], u_ref[1] = system.u_min, system.u_max
    return Observation(x, x_ref, u_ref, torch.rand(count, 1, generator=g))


def _policy(system, bound_mean, seed=0):
    torch.manual_seed(seed)
    policy = GaussianPolicy(PolicyConfig(system.name, bound_mean=bound_mean), system)
    with torch.no_grad():  # far from δu = 0, so that the squash is exercised
        policy.net[-1].weight.normal_(0, 3.0)
        policy.net[-1].bias.normal_(0, 3.0)
    return policy


@pytest.mark.parametrize("name", ["car", "quadrotor"])
def test_a_bounded_mean_is_the_tanh_of_the_shifted_output_and_stays_in_U(name):
    system = make_system(name)
    obs = _observations(system)
    centre, half = (system.u_max + system.u_min) / 2, (system.u_max - system.u_min) / 2
    bias = torch.tensor([40.0, -40.0, 0.7, -0.3])[: system.m]
    for bound in (False, True):
        policy = GaussianPolicy(PolicyConfig(name, bound_mean=bound), system)
        with torch.no_grad():
            policy.net[-1].weight.zero_()
            policy.net[-1].bias.copy_(bias)
            u = obs.u_ref + policy.mean(*obs)
        if not bound:
            torch.testing.assert_close(u - obs.u_ref, (half * bias).expand_as(u))
            continue
        ref = ((obs.u_ref - centre) / half).clamp(-0.999, 0.999)
        torch.testing.assert_close(u, centre + half * torch.tanh(bias + torch.atanh(ref)))
        # Inside U up to the rounding of the sum u* + δu (float32).
        slack = 1e-6 * (1 + system.u_max.abs())
        assert bool(((u >= system.u_min - slack) & (u <= system.u_max + slack)).all())
        # An output of zero is the open-loop reference, as the unbounded policy starts.
        with torch.no_grad():
            policy.net[-1].bias.zero_()
            still = policy.mean(*obs)
        inside = ((obs.u_ref - centre).abs() < 0.999 * half).all(-1)
        assert float(still[inside].abs().max()) < 1e-5


@pytest.mark.parametrize("bound_mean", [False, True])
def test_the_stack_gives_the_policys_mean_and_gain(bound_mean):
    """μ from the stack's training pass, its collection pass and its forward tangents equal
    the module's; K equals vmap(jacrev) of the module's mean in x."""
    system = make_system("car")
    pairs = [(_policy(system, bound_mean, s), Critic(system)) for s in range(2)]
    stack = LearnerStack(pairs, lr=(1e-3, 1e-3))
    obs = _observations(system)
    stacked = Observation(*(field.expand(2, *field.shape) for field in obs))
    features = stack.features(stacked)
    encoder = pairs[0][0].encoder

    def encode(x, x_ref, u_ref, t):
        return encoder(x[None], x_ref[None], u_ref[None], t[None])[0]

    d_features = vmap(jacrev(encode))(*obs).expand(2, -1, -1, -1)
    mu, gain = stack.mean_and_gain(features, d_features)
    # The penalty's gradient in θ flows through μ and K (and so through the squash's slope).
    leaves = stack.leaves[: sum(slot.part == 0 for slot in stack.slots)]
    grads = torch.autograd.grad((mu**2).sum() + (gain**2).sum(), leaves, allow_unused=True)
    grads = torch.cat(
        [
            (torch.zeros_like(leaf) if g is None else g).reshape(2, -1)
            for leaf, g in zip(leaves, grads, strict=True)
        ],
        dim=1,
    )
    with torch.no_grad():
        collected = stack.frozen_mean()(stacked)
        trained = stack.mean(features)
    for s, (policy, _) in enumerate(pairs):

        def mean_of(x, x_ref, u_ref, t, policy=policy):
            return policy.mean(x[None], x_ref[None], u_ref[None], t[None])[0]

        expected = policy.mean(*obs)
        expected_gain = vmap(jacrev(mean_of))(*obs)
        loss = (expected**2).sum() + (expected_gain**2).sum()
        expected_grads = torch.autograd.grad(loss, list(policy.parameters()), allow_unused=True)
        flat = torch.cat(
            [
                torch.zeros(p.numel()) if g is None else g.reshape(-1)
                for p, g in zip(policy.parameters(), expected_grads, strict=True)
            ]
        )
        for got in (mu[s], collected[s], trained[s]):
            torch.testing.assert_close(got, expected.detach(), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(gain[s].detach(), expected_gain.detach(), atol=1e-5, rtol=1e-5)
        # float32 sums of large terms: compared relative to the gradient's norm
        assert float((grads[s] - flat).norm() / flat.norm()) < 1e-5


def test_a_stack_refuses_policies_that_bound_their_mean_differently():
    system = make_system("car")
    pairs = [(_policy(system, bound, 0), Critic(system)) for bound in (False, True)]
    with pytest.raises(ValueError, match="bounds its mean"):
        LearnerStack(pairs, lr=(1e-3, 1e-3))


def test_the_option_reaches_the_policy_and_its_file(tmp_path):
    config = preset_config("ppo", "car", "smoke")
    raw = to_dict(config)
    raw["ppo"]["bound_mean"] = True
    generators = {name: torch.Generator() for name in ("actions", "ppo", "cmg")}
    algorithm = algorithm_class("ppo")(from_dict(TrainConfig, raw), make_system("car"), generators)
    assert algorithm.policy.config.bound_mean
    save_policy(tmp_path / "policy.pt", algorithm.policy)
    assert load_policy(tmp_path / "policy.pt").config.bound_mean
    # A policy file and a run config written before the option existed: unbounded, and a
    # run of today's default sees no change in them.
    payload = torch.load(tmp_path / "policy.pt", weights_only=True)
    del payload["config"]["bound_mean"]
    torch.save(payload, tmp_path / "old.pt")
    assert not load_policy(tmp_path / "old.pt").config.bound_mean
    del raw["ppo"]["bound_mean"]
    assert not from_dict(TrainConfig, raw).ppo.bound_mean
    assert algorithm_class("ppo").config_changes(raw, config) == []
    raw["ppo"]["bound_mean"] = True
    assert algorithm_class("ppo").config_changes(raw, config) != []
    assert algorithm_class("c3m").config_changes(raw, config) == []  # C3M has its own actor
