"""Confidence intervals of rates: every share a report prints comes with its 95% interval."""

from __future__ import annotations

import math
from statistics import NormalDist

__all__ = ["format_rate", "rate_with_interval", "wilson_interval"]


def wilson_interval(
    successes: int, trials: int, *, confidence: float = 0.95
) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion ``successes / trials``.

    Unlike the normal approximation it stays inside ``[0, 1]`` and keeps a width at ``0`` and
    at ``trials``, where a filter's safe rate often sits. It assumes independent trials: for
    rollouts from independent starts that holds; for steps of one rollout or states of one
    grid it does not, and the interval is then narrower than the spread over fresh draws.

    Args:
        successes: the count, ``0 <= successes <= trials``.
        trials: the number of trials, at least 1.
        confidence: the interval's coverage, in ``(0, 1)``.

    Returns:
        ``(low, high)``.

    Raises:
        ValueError: the counts are not integers in range, or ``confidence`` is not in
            ``(0, 1)``.

    Examples:
        >>> [round(x, 3) for x in wilson_interval(249, 250)]
        [0.978, 0.999]
        >>> [round(x, 3) for x in wilson_interval(27, 30)]
        [0.744, 0.965]
        >>> wilson_interval(0, 10)[0]
        0.0
    """
    if isinstance(successes, bool) or isinstance(trials, bool):
        raise ValueError("wilson_interval: successes and trials must be counts, not booleans.")
    if not (isinstance(successes, int) and isinstance(trials, int)) or not (
        0 <= successes <= trials and trials >= 1
    ):
        raise ValueError(
            "wilson_interval: need integer counts with 0 <= successes <= trials and trials >= 1, "
            f"got successes={successes!r}, trials={trials!r}."
        )
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"wilson_interval: confidence must be in (0, 1), got {confidence!r}.")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    z2 = z * z
    centre = (successes + z2 / 2) / (trials + z2)
    half = z * math.sqrt(successes * (trials - successes) / trials + z2 / 4) / (trials + z2)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_with_interval(name: str, successes: int, trials: int) -> dict[str, float | list | None]:
    """A rate and its 95% Wilson interval as metrics entries: ``name`` and ``name + "_ci95"``.

    Args:
        name: the rate's key.
        successes: the count.
        trials: the number of trials; ``0`` gives ``None`` for both entries (no such trials).

    Examples:
        >>> entries = rate_with_interval("safe_rate", 249, 250)
        >>> entries["safe_rate"], [round(x, 3) for x in entries["safe_rate_ci95"]]
        (0.996, [0.978, 0.999])
        >>> rate_with_interval("rescue_rate", 0, 0)
        {'rescue_rate': None, 'rescue_rate_ci95': None}
    """
    if trials == 0:
        return {name: None, f"{name}_ci95": None}
    return {name: successes / trials, f"{name}_ci95": list(wilson_interval(successes, trials))}


def format_rate(metrics: dict, name: str, digits: int = 3) -> str:
    """``0.996 [0.978, 0.999]``: a rate of a metrics block with its interval, if it has one.

    Args:
        metrics: a block holding ``name`` and, optionally, ``name + "_ci95"``.
        name: the rate's key.
        digits: decimals printed.

    Returns:
        The text; ``n/a`` for a missing, ``None`` or NaN rate.

    Examples:
        >>> format_rate(rate_with_interval("safe_rate", 249, 250), "safe_rate")
        '0.996 [0.978, 0.999]'
        >>> format_rate({"fpr": 0.25}, "fpr"), format_rate({}, "fpr")
        ('0.250', 'n/a')
    """
    value = metrics.get(name)
    if value is None or value != value:
        return "n/a"
    interval = metrics.get(f"{name}_ci95")
    if interval is None:
        return f"{value:.{digits}f}"
    low, high = interval
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
