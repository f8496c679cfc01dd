"""Several seeds' training environments stepped as one batch (issue 14).

Each seed of a run keeps its own :class:`~cac.sim.tracking.TrackingEnv`: its generator, its
reference pool, its queue of episode starts and its saved state. :class:`SeedEnvs` steps S of
them, N environments each, as one environment of S·N (one simulator call instead of S), and
draws each finished episode's successor from the generator of the seed it belongs to, so that
every seed sees exactly the episodes it would see alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from cac.sim.references import ReferenceBank
from cac.sim.tracking import Observation, SimState, TrackingEnv, _Starts


class SeedEnvs(TrackingEnv):
    """S reset member environments of one system and size as one of S·N; seed s's
    environments are [sN, (s+1)N).

    Build it after resetting (or restoring) the members; :meth:`scatter` writes the current
    state back into them before they are saved.
    """

    def __init__(self, members: Sequence[TrackingEnv]) -> None:
        first = members[0]
        if any(e.system.name != first.system.name or e.num_envs != first.num_envs for e in members):
            raise ValueError("seed environments must share one system and one size")
        if any(e.reward_fn is not first.reward_fn or not e.autoreset for e in members):
            raise ValueError("seed environments must share one reward and reset automatically")
        if any(e.state is None or e.bank is None for e in members):
            raise RuntimeError("reset every seed's environment before stepping them together")
        super().__init__(first.system, first.num_envs * len(members), reward_fn=first.reward_fn)
        self.members = list(members)
        banks = [e.bank for e in members]
        assert all(b is not None for b in banks)  # checked above
        self._offsets = [0]
        for bank in banks[:-1]:
            self._offsets.append(self._offsets[-1] + bank.size)  # type: ignore[union-attr]
        self.bank = ReferenceBank(
            *(torch.cat([getattr(b, name) for b in banks]) for name in ("x", "u", "length"))
        )
        states = [e.state for e in members]
        observations = [e.observation() for e in members]
        self.state = SimState(
            torch.cat([s.x for s in states]),  # type: ignore[union-attr]
            torch.cat([s.k for s in states]),  # type: ignore[union-attr]
            torch.cat([s.ref + o for s, o in zip(states, self._offsets, strict=True)]),  # type: ignore[union-attr]
            torch.cat([s.length for s in states]),  # type: ignore[union-attr]
        )
        self._obs = Observation(*(torch.cat(f) for f in zip(*observations, strict=True)))

    def reset(self, seed: int | None = None) -> Observation:
        raise RuntimeError("reset the seeds' own environments, then build SeedEnvs anew")

    def _restarts(self, idx: Tensor) -> _Starts:
        N = self.members[0].num_envs
        owners = idx // N
        parts = []
        for s in torch.unique_consecutive(owners).tolist():
            count = int((owners == s).sum())
            new = self.members[s]._draw_starts(count)
            parts.append(new._replace(ref=new.ref + self._offsets[s]))
        return _Starts(*(torch.cat(f) for f in zip(*parts, strict=True)))

    def scatter(self) -> None:
        """Write each seed's part of the current state into its own environment."""
        assert self.state is not None and self._obs is not None
        N = self.members[0].num_envs
        for s, env in enumerate(self.members):
            rows = slice(s * N, (s + 1) * N)
            # Copies, so that a member's saved state holds its own rows only.
            x, k, ref, length = (f[rows].clone() for f in self.state)
            env.state = SimState(x, k, ref - self._offsets[s], length)
            env._obs = Observation(*(f[rows].clone() for f in self._obs))
