"""Conformal calibration of the failure threshold ``delta``."""

from __future__ import annotations

import math

import torch

__all__ = ["conformal_rank", "conformal_threshold"]


def conformal_rank(num_scores: int, alpha: float) -> int:
    """The finite-sample rank ``ceil((1 - alpha) (n + 1))`` of split conformal prediction.

    Args:
        num_scores: number of calibration scores ``n``.
        alpha: miscoverage level in ``(0, 1)``.

    Returns:
        The 1-based rank ``k`` of the threshold among the sorted scores.

    Raises:
        ValueError: ``alpha`` is outside ``(0, 1)``, or ``n`` is too small for the rank to exist
            (``k > n``: no finite threshold has the guarantee).

    Examples:
        >>> conformal_rank(99, 0.1)
        90
        >>> conformal_rank(10, 0.05)
        Traceback (most recent call last):
        ...
        ValueError: conformal_rank: 10 scores are too few for alpha = 0.05 (rank 11 > n = 10); ...
    """
    if not (isinstance(alpha, int | float) and 0.0 < alpha < 1.0):
        raise ValueError(f"conformal_rank: alpha must be in (0, 1), got {alpha!r}.")
    if not isinstance(num_scores, int) or num_scores < 1:
        raise ValueError(f"conformal_rank: num_scores must be an int >= 1, got {num_scores!r}.")
    rank = math.ceil((1.0 - alpha) * (num_scores + 1) - 1e-9)
    if rank > num_scores:
        needed = math.ceil((1.0 - alpha) / alpha - 1e-9)
        raise ValueError(
            f"conformal_rank: {num_scores} scores are too few for alpha = {alpha} "
            f"(rank {rank} > n = {num_scores}); at least {needed} are needed."
        )
    return rank


def conformal_threshold(scores: torch.Tensor, alpha: float) -> torch.Tensor:
    """Class-conditional split-conformal threshold: the ``ceil((1 - alpha)(n + 1))``-th score.

    With ``scores`` the nonconformity scores ``s_j = -cos(P(z_j), P(z_j'))`` of ``n``
    calibration pairs labelled similar (one pair per independent draw, exchangeable with test
    pairs), a new similar pair's score is at most the threshold with probability at least
    ``1 - alpha``. A rank beyond ``n`` is an error, never clamped to the largest score.

    Args:
        scores: 1-D tensor of finite scores, on any device.
        alpha: miscoverage level in ``(0, 1)``.

    Returns:
        The threshold ``delta``, a 0-d tensor on the scores' device.

    Raises:
        ValueError: ``scores`` is not 1-D, is empty, holds NaN or inf, or is too short for
            ``alpha`` (see :func:`conformal_rank`).

    Examples:
        >>> import torch
        >>> scores = torch.arange(1.0, 100.0)  # 1, 2, ..., 99
        >>> conformal_threshold(scores, alpha=0.1)
        tensor(90.)
    """
    if scores.ndim != 1:
        raise ValueError(
            f"conformal_threshold: scores must be 1-D, got shape {tuple(scores.shape)}."
        )
    if scores.numel() == 0:
        raise ValueError("conformal_threshold: no scores given.")
    if not torch.isfinite(scores).all():
        raise ValueError("conformal_threshold: scores contain NaN or inf.")
    rank = conformal_rank(scores.numel(), alpha)
    return scores.kthvalue(rank).values
