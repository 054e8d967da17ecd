import math

import pytest
import torch

from anysafe_trl.calibration import conformal_rank, conformal_threshold


@pytest.mark.parametrize(
    "n, alpha, rank", [(99, 0.1, 90), (100, 0.1, 91), (3000, 0.005, 2986), (19, 0.05, 19)]
)
def test_rank_is_the_finite_sample_one(n, alpha, rank):
    assert conformal_rank(n, alpha) == rank == math.ceil((1 - alpha) * (n + 1) - 1e-9)


def test_threshold_is_the_kth_smallest_score_whatever_the_order():
    scores = torch.randperm(99).float()  # 0 .. 98 shuffled
    assert conformal_threshold(scores, 0.1).item() == 89.0


def test_coverage_holds_for_exchangeable_scores():
    generator = torch.Generator().manual_seed(0)
    n, alpha, trials = 49, 0.2, 4000
    scores = torch.rand(trials, n + 1, generator=generator)
    thresholds = torch.stack([conformal_threshold(row[:n], alpha) for row in scores])
    coverage = (scores[:, n] <= thresholds).float().mean().item()
    expected = conformal_rank(n, alpha) / (n + 1)  # exactly 0.8 for continuous scores
    assert coverage == pytest.approx(
        expected, abs=3 * math.sqrt(expected * (1 - expected) / trials)
    )
    assert expected >= 1 - alpha


@pytest.mark.parametrize(
    "scores, alpha, message",
    [
        (torch.rand(10), 0.05, "too few"),
        (torch.rand(10), 0.0, "alpha"),
        (torch.rand(10), 1.0, "alpha"),
        (torch.rand(2, 5), 0.5, "1-D"),
        (torch.tensor([]), 0.5, "no scores"),
        (torch.tensor([0.1, float("nan")]), 0.5, "NaN"),
    ],
)
def test_bad_input_raises(scores, alpha, message):
    with pytest.raises(ValueError, match=message):
        conformal_threshold(scores, alpha)
