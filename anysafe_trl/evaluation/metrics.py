"""Classification and rollout metrics of safety filters, with *positive = safe*."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase

from anysafe_trl.evaluation.intervals import rate_with_interval

__all__ = [
    "SafetyConfusion",
    "intervention_selectivity",
    "kept_progress",
    "rescue_rates",
    "rollout_metrics",
]


@dataclass(frozen=True)
class SafetyConfusion:
    """Confusion counts of a safety classifier, where *positive* means *safe*.

    Counts are summed over everything they are built from (constraints, headings, grid states)
    and over additions, before any ratio is taken. A ratio whose denominator is zero (for
    example the FPR when no state is unsafe) is ``nan``.

    Args:
        safe_as_safe: truly safe states predicted safe (true positives).
        unsafe_as_safe: truly unsafe states predicted safe (false positives, the dangerous error).
        unsafe_as_unsafe: truly unsafe states predicted unsafe (true negatives).
        safe_as_unsafe: truly safe states predicted unsafe (false negatives, conservatism).

    Examples:
        >>> import torch
        >>> counts = SafetyConfusion.from_labels(
        ...     predicted_safe=torch.tensor([True, True, False, False, True]),
        ...     truly_safe=torch.tensor([True, False, False, True, True]))
        >>> counts.fpr, counts.recall, round(counts.precision, 3)
        (0.5, 0.6666666666666666, 0.667)
        >>> (counts + counts).safe_as_safe
        4
    """

    safe_as_safe: int = 0
    unsafe_as_safe: int = 0
    unsafe_as_unsafe: int = 0
    safe_as_unsafe: int = 0

    def __post_init__(self) -> None:
        for name, count in asdict(self).items():
            if not isinstance(count, int) or count < 0:
                raise ValueError(f"SafetyConfusion: {name} must be a count >= 0, got {count!r}.")

    @classmethod
    def from_labels(cls, predicted_safe: torch.Tensor, truly_safe: torch.Tensor) -> SafetyConfusion:
        """Count predictions against ground truth; both boolean tensors of one shape.

        Args:
            predicted_safe: ``True`` where the classifier says safe.
            truly_safe: ``True`` where the ground truth says safe.
        """
        if predicted_safe.shape != truly_safe.shape:
            raise ValueError(
                "SafetyConfusion.from_labels: predicted_safe and truly_safe must have one shape, "
                f"got {tuple(predicted_safe.shape)} and {tuple(truly_safe.shape)}."
            )
        if predicted_safe.dtype != torch.bool or truly_safe.dtype != torch.bool:
            raise TypeError("SafetyConfusion.from_labels: labels must be boolean tensors.")
        return cls(
            safe_as_safe=int((predicted_safe & truly_safe).sum()),
            unsafe_as_safe=int((predicted_safe & ~truly_safe).sum()),
            unsafe_as_unsafe=int((~predicted_safe & ~truly_safe).sum()),
            safe_as_unsafe=int((~predicted_safe & truly_safe).sum()),
        )

    def __add__(self, other: SafetyConfusion) -> SafetyConfusion:
        return SafetyConfusion(
            *(a + b for a, b in zip(asdict(self).values(), asdict(other).values(), strict=True))
        )

    @property
    def fpr(self) -> float:
        """Unsafe states predicted safe over all unsafe states."""
        return _ratio(self.unsafe_as_safe, self.unsafe_as_safe + self.unsafe_as_unsafe)

    @property
    def recall(self) -> float:
        """Safe states predicted safe over all safe states."""
        return _ratio(self.safe_as_safe, self.safe_as_safe + self.safe_as_unsafe)

    @property
    def precision(self) -> float:
        """Truly safe states among those predicted safe."""
        return _ratio(self.safe_as_safe, self.safe_as_safe + self.unsafe_as_safe)

    @property
    def f1(self) -> float:
        """Harmonic mean of precision and recall."""
        return _ratio(
            2 * self.safe_as_safe, 2 * self.safe_as_safe + self.unsafe_as_safe + self.safe_as_unsafe
        )

    @property
    def balanced_accuracy(self) -> float:
        """Mean of the recall of safe states and the recall of unsafe states (1 - FPR)."""
        return (self.recall + 1.0 - self.fpr) / 2

    @property
    def unsafe_iou(self) -> float:
        """Intersection over union of the predicted and the true unsafe sets."""
        return _ratio(
            self.unsafe_as_unsafe, self.unsafe_as_unsafe + self.unsafe_as_safe + self.safe_as_unsafe
        )

    def summary(self) -> dict[str, float | list | None]:
        """All ratios by name, as in the paper's tables, with the intervals of the shares.

        ``fpr_ci95``, ``recall_ci95`` and ``precision_ci95`` are 95% Wilson intervals. They
        treat every counted state as an independent trial; states of one grid and one
        constraint are not, so they are narrower than the spread over fresh constraints and
        seeds.
        """
        unsafe = self.unsafe_as_safe + self.unsafe_as_unsafe
        safe = self.safe_as_safe + self.safe_as_unsafe
        called_safe = self.safe_as_safe + self.unsafe_as_safe
        intervals = {
            **rate_with_interval("fpr", self.unsafe_as_safe, unsafe),
            **rate_with_interval("recall", self.safe_as_safe, safe),
            **rate_with_interval("precision", self.safe_as_safe, called_safe),
        }
        return {
            "fpr": self.fpr,
            "recall": self.recall,
            "precision": self.precision,
            "f1": self.f1,
            "balanced_accuracy": self.balanced_accuracy,
            "unsafe_iou": self.unsafe_iou,
            **{name: value for name, value in intervals.items() if name.endswith("_ci95")},
        }


def rollout_metrics(results: TensorDictBase) -> dict[str, float | int | list]:
    """Safe rate, how many left the arena, and mean minimum distance over a batch of rollouts.

    Args:
        results: the output of [`check_rollouts`][anysafe_trl.tasks.dubins.check_rollouts],
            any batch shape.

    Returns:
        ``safe_rate`` (rollouts that never entered their disk), ``left_arena`` (the share that
        ended by leaving the arena without failing, which the protocol scores safe), each with
        its 95% Wilson interval (``..._ci95``), ``mean_min_distance`` (mean over rollouts of
        the smallest distance to the disk's centre) and ``num_rollouts``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> results = TensorDict(failed=torch.tensor([False, True]),
        ...                      left_arena=torch.tensor([True, False]),
        ...                      min_distance=torch.tensor([0.6, 0.2]), batch_size=[2])
        >>> metrics = rollout_metrics(results)
        >>> metrics["safe_rate"], metrics["left_arena"], metrics["num_rollouts"]
        (0.5, 0.5, 2)
        >>> [round(x, 3) for x in metrics["safe_rate_ci95"]]
        [0.095, 0.905]
    """
    count = results.batch_size.numel()
    if count == 0:
        raise ValueError("rollout_metrics: no rollouts given.")
    failed = results["failed"].reshape(-1)
    left = results["left_arena"].reshape(-1) & ~failed
    return {
        **rate_with_interval("safe_rate", int((~failed).sum()), count),
        **rate_with_interval("left_arena", int(left.sum()), count),
        "mean_min_distance": results["min_distance"].float().mean().item(),
        "num_rollouts": count,
    }


def rescue_rates(filtered: TensorDictBase, unfiltered: TensorDictBase) -> dict:
    """Among the starts where the task policy alone fails, the share the filter keeps safe.

    The safe rate alone credits a filter with every start the task policy survives anyway;
    the rescue rate counts only the starts where the filter had something to do. Leaving the
    arena ends a rollout and counts as safe, so a filter can "rescue" by driving out of it;
    ``rescue_in_arena`` counts only the rollouts kept safe that stayed in the arena to the end.

    Args:
        filtered: [`check_rollouts`][anysafe_trl.tasks.dubins.check_rollouts] results with
            the filter (or of any other policy, such as a trivial reference), with
            ``"failed"`` and ``"left_arena"``.
        unfiltered: the results of the task policy alone, from the same starts, row for row.

    Returns:
        ``rescue_rate`` and ``rescue_in_arena`` with their 95% Wilson intervals
        (``..._ci95``), and ``rescue_starts``, the number of starts where the task policy alone
        fails. Both rates are ``None`` when it never fails.

    Raises:
        ValueError: the two batches differ in shape.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> alone = TensorDict(failed=torch.tensor([True, True, False]), batch_size=[3])
        >>> shielded = TensorDict(failed=torch.tensor([False, True, False]),
        ...                       left_arena=torch.tensor([True, False, False]), batch_size=[3])
        >>> rates = rescue_rates(shielded, alone)
        >>> rates["rescue_rate"], rates["rescue_in_arena"], rates["rescue_starts"]
        (0.5, 0.0, 2)
    """
    if filtered.batch_size != unfiltered.batch_size:
        raise ValueError(
            f"rescue_rates: the filtered and unfiltered results must come from the same starts, "
            f"got batches {tuple(filtered.batch_size)} and {tuple(unfiltered.batch_size)}."
        )
    needed = unfiltered["failed"].reshape(-1)
    kept = ~filtered["failed"].reshape(-1)[needed]
    stayed = kept & ~filtered["left_arena"].reshape(-1)[needed]
    starts = int(needed.sum())
    return {
        **rate_with_interval("rescue_rate", int(kept.sum()), starts),
        **rate_with_interval("rescue_in_arena", int(stayed.sum()), starts),
        "rescue_starts": starts,
    }


def intervention_selectivity(
    filtered: torch.Tensor, distances: torch.Tensor, *, far: float
) -> dict[str, float | None]:
    """How selectively a filter intervenes along rollouts: the cost side of a safety claim.

    A filter that is always on keeps every failure out trivially; these numbers tell it apart
    from one that steps in only near the failure.

    Args:
        filtered: ``[rollouts, steps]`` booleans, ``True`` where the filter replaced the task
            action.
        distances: ``[rollouts, steps]`` distance to the failure when each decision was taken.
        far: distances above this are far from the failure.

    Returns:
        ``steps_filtered`` (share of all steps), ``steps_filtered_while_far`` (share of the
        steps taken far from the failure; ``None`` without such steps),
        ``rollouts_with_intervention``, and the distance at each rollout's first intervention:
        ``first_intervention_distance_median`` and ``..._p10`` (``None`` without any).

    Examples:
        >>> import torch
        >>> distances = torch.tensor([[0.3, 0.2, 0.1, 0.02], [0.3, 0.3, 0.3, 0.3]])
        >>> always_on = torch.ones(2, 4, dtype=torch.bool)
        >>> intervention_selectivity(always_on, distances, far=0.05)["steps_filtered_while_far"]
        1.0
        >>> near_only = distances < 0.05
        >>> intervention_selectivity(near_only, distances, far=0.05)["steps_filtered_while_far"]
        0.0
    """
    if filtered.shape != distances.shape or filtered.ndim != 2:
        raise ValueError(
            "intervention_selectivity: filtered and distances must both be [rollouts, steps], "
            f"got {tuple(filtered.shape)} and {tuple(distances.shape)}."
        )
    if filtered.dtype != torch.bool:
        raise TypeError("intervention_selectivity: filtered must be a boolean tensor.")
    is_far = distances > far
    intervened = filtered.any(-1)
    first = filtered.float().argmax(-1)
    at_first = distances[intervened, first[intervened]].double()
    return {
        "steps_filtered": filtered.float().mean().item(),
        "steps_filtered_while_far": filtered[is_far].float().mean().item()
        if is_far.any()
        else None,
        "rollouts_with_intervention": intervened.float().mean().item(),
        "first_intervention_distance_median": at_first.quantile(0.5).item()
        if len(at_first)
        else None,
        "first_intervention_distance_p10": at_first.quantile(0.1).item() if len(at_first) else None,
    }


def kept_progress(filtered: torch.Tensor, unfiltered: torch.Tensor) -> float:
    """Share of the task's own total progress that the filtered rollouts keep.

    Progress is signed and measured toward the task's own goal (for sweeping: how much closer
    the objects got to the sweep's goal), and each filtered rollout is credited at most the
    unfiltered one's: a fallback that moves things the wrong way counts against the share, and
    one that moves them more than the task would have earns nothing extra. The share is of the
    total, not a mean of per-rollout shares, so that a rollout whose task made little progress
    does not outweigh the others.

    Args:
        filtered: ``[rollouts]`` progress of each filtered rollout.
        unfiltered: ``[rollouts]`` the same rollouts without the filter; all positive.

    Returns:
        ``sum(min(filtered, unfiltered)) / sum(unfiltered)`` (``1``: the filter cost nothing;
        below ``0``: it undid more of the task's work than it kept).

    Examples:
        >>> import torch
        >>> kept_progress(torch.tensor([0.0, 0.75]), torch.tensor([0.25, 0.75]))
        0.75
        >>> kept_progress(torch.tensor([0.5, -0.25]), torch.tensor([0.25, 0.25]))  # capped; undone
        0.0
    """
    if filtered.shape != unfiltered.shape or filtered.ndim != 1 or filtered.numel() == 0:
        raise ValueError(
            "kept_progress: filtered and unfiltered must be two non-empty [rollouts] "
            f"tensors, got {tuple(filtered.shape)} and {tuple(unfiltered.shape)}."
        )
    if not bool((unfiltered > 0).all()):
        raise ValueError("kept_progress: every unfiltered rollout must make progress (> 0).")
    capped = torch.minimum(filtered.double(), unfiltered.double())
    return (capped.sum() / unfiltered.double().sum()).item()


def _ratio(numerator: int, denominator: int) -> float:
    return numerator / denominator if denominator else float("nan")
