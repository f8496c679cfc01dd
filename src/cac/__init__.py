"""cac: Contraction Actor-Critic, contraction-guided reinforcement learning for path tracking."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("contraction-actor-critic")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"

from cac.sim.registration import register_envs

register_envs()
