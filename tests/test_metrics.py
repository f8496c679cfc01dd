import math

import pytest
import torch

from cac.eval.metrics import mauc, mean_ci95, normalised_error, paired_t_ci95


def test_mauc_full_length_constant_and_linear():
    dt, L = 0.03, 200
    ones = torch.ones(1, L + 1)
    assert float(mauc(ones, torch.tensor([L]), torch.tensor([L]), dt)) == pytest.approx(6.0)
    linear = (1 - torch.arange(L + 1) / L).unsqueeze(0).double()
    assert float(mauc(linear, torch.tensor([L]), torch.tensor([L]), dt)) == pytest.approx(3.0)


def test_mauc_early_termination_is_scaled_up():
    # Executed T = 100 of L = 200 steps at constant error 1: area 3.0, scaled by L/T = 2.
    e = torch.ones(1, 201)
    e[0, 101:] = 99.0  # padding past the end never counts
    assert float(mauc(e, torch.tensor([100]), torch.tensor([200]), 0.03)) == pytest.approx(6.0)


def test_mauc_by_hand():
    # e = (1, 0.5, 0.25), T = 2, L = 4, dt = 0.1: trapz = 0.1·(0.75 + 0.375) = 0.1125, ×2.
    e = torch.tensor([[1.0, 0.5, 0.25, 7.0]])
    assert float(mauc(e, torch.tensor([2]), torch.tensor([4]), 0.1)) == pytest.approx(0.225)


def test_mauc_batched_matches_per_episode():
    g = torch.Generator().manual_seed(0)
    e = torch.rand(5, 11, generator=g)
    steps, length = torch.tensor([10, 3, 1, 7, 10]), torch.tensor([10, 10, 4, 9, 10])
    batched = mauc(e, steps, length, 0.5)
    for i in range(5):
        T = int(steps[i])
        area = 0.5 * sum(0.5 * (float(e[i, t]) + float(e[i, t + 1])) for t in range(T))
        assert float(batched[i]) == pytest.approx(float(length[i]) / T * area, rel=1e-6)


def test_mauc_rejects_bad_steps():
    with pytest.raises(ValueError, match="at least one executed step"):
        mauc(torch.ones(1, 3), torch.tensor([0]), torch.tensor([2]), 0.1)
    with pytest.raises(ValueError, match="fewer columns"):
        mauc(torch.ones(1, 3), torch.tensor([3]), torch.tensor([3]), 0.1)


def test_normalised_error():
    e = torch.tensor([[2.0, 1.0, 0.5]])
    torch.testing.assert_close(normalised_error(e), torch.tensor([[1.0, 0.5, 0.25]]))
    with pytest.raises(ValueError, match=r"zero initial error in episode\(s\) \[1\]"):
        normalised_error(torch.tensor([[1.0, 1.0], [0.0, 1.0]]))


def test_mean_ci95():
    mean, half = mean_ci95([1.0, 2.0, 3.0, 4.0])
    assert mean == pytest.approx(2.5)
    assert half == pytest.approx(1.96 * math.sqrt(5 / 3) / 2)
    assert mean_ci95([3.0]) == (3.0, None)
    with pytest.raises(ValueError, match="non-finite"):
        mean_ci95([1.0, float("nan")])


def test_paired_t_ci95_is_the_t_interval_of_the_differences():
    # d = (1, 2, 3): mean 2, s = 1; t(0.975, 2) = 4.302653 (Student's table).
    mean, half = paired_t_ci95([1.5, 2.0, 3.25], [0.5, 0.0, 0.25])
    assert mean == pytest.approx(2.0)
    assert half == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert paired_t_ci95([1.0], [0.5]) == (0.5, None)
    with pytest.raises(ValueError, match="as many a as b"):
        paired_t_ci95([1.0, 2.0], [1.0])
