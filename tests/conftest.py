import pytest
import torch

from cac.systems import available_systems, make_system


@pytest.fixture(params=available_systems())
def system(request):
    return make_system(request.param)


def random_states(system, count, generator, dtype=torch.float64):
    """States drawn uniformly from X (angles kept away from the box edge)."""
    lo, hi = system.x_min.to(dtype), system.x_max.to(dtype)
    return lo + (hi - lo) * torch.rand(count, system.n, generator=generator, dtype=dtype)
