"""Choosing a filter's switch margin on validation rollouts, for any env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from anysafe_trl.evaluation.intervals import wilson_interval

__all__ = ["MarginTrial", "SwitchMarginChoice", "choose_switch_margin"]

Policy = Callable[[TensorDictBase], TensorDictBase]


@dataclass(frozen=True)
class MarginTrial:
    """What one switch margin gave on the validation rollouts.

    Args:
        switch_margin: the margin tried.
        violations: validation episodes that entered the failure set.
        episodes: validation episodes.
        steps_filtered: share of all steps whose action the filter replaced.

    Examples:
        >>> trial = MarginTrial(0.1, violations=3, episodes=100, steps_filtered=0.25)
        >>> trial.violation_rate, [round(x, 3) for x in trial.violation_ci95]
        (0.03, [0.01, 0.085])
    """

    switch_margin: float
    violations: int
    episodes: int
    steps_filtered: float

    @property
    def violation_rate(self) -> float:
        """Share of the validation episodes that entered the failure set."""
        return self.violations / self.episodes

    @property
    def violation_ci95(self) -> tuple[float, float]:
        """The violation rate's 95% Wilson interval."""
        return wilson_interval(self.violations, self.episodes)


@dataclass(frozen=True)
class SwitchMarginChoice:
    """The smallest switch margin that meets a violation target, and every margin tried.

    Args:
        switch_margin: the chosen margin, ``None`` when no margin tried meets the target.
        target: the largest violation rate allowed.
        trials: each margin tried, in increasing order.

    Examples:
        >>> trials = (MarginTrial(0.0, 9, 100, 0.05), MarginTrial(0.2, 1, 100, 0.2))
        >>> choice = SwitchMarginChoice(0.2, target=0.02, trials=trials)
        >>> print(choice.table().splitlines()[3])
        | 0.2 | 0.010 [0.002, 0.054] | 0.200 | chosen |
    """

    switch_margin: float | None
    target: float
    trials: tuple[MarginTrial, ...]

    def table(self) -> str:
        """The trials as a Markdown table: violations with their interval, steps filtered."""
        lines = [
            "| switch margin | violations [95% CI] | steps filtered | |",
            "|---|---|---|---|",
        ]
        for trial in self.trials:
            low, high = trial.violation_ci95
            chosen = "chosen" if trial.switch_margin == self.switch_margin else ""
            lines.append(
                f"| {trial.switch_margin:g} | {trial.violation_rate:.3f} [{low:.3f}, {high:.3f}] "
                f"| {trial.steps_filtered:.3f} | {chosen} |"
            )
        return "\n".join(lines)


def choose_switch_margin(
    make_filter: Callable[[float], Policy],
    rollout: Callable[[Policy], TensorDictBase],
    violated: Callable[[TensorDictBase], torch.Tensor],
    *,
    target: float,
    margins: Sequence[float] = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5),
    filtered_key: str = "filtered",
) -> SwitchMarginChoice:
    """Roll the filter out at each switch margin and keep the smallest that meets ``target``.

    A larger margin hands control to the fallback earlier: fewer violations, more steps
    filtered. Choose it on validation rollouts, then report the chosen filter on test rollouts
    that the choice never saw. The rule reads the violation rate's point estimate; each
    trial's interval says how far the validation episodes pin it down.

    Args:
        make_filter: the filter at a switch margin, e.g. ``lambda m:
            LeastRestrictiveFilter(task, actor, critic, threshold=delta, switch_margin=m)``.
        rollout: rolls the validation episodes out under a policy (the same starts and
            constraints for every margin) and returns the rollout, ``[episodes, steps]``.
        violated: whether each episode of a rollout entered the failure set, ``[episodes]``.
        target: the largest violation rate allowed, in ``[0, 1]``.
        margins: the switch margins to try.
        filtered_key: the rollout's entry that says whether the filter replaced an action.

    Returns:
        The chosen margin with every margin's violations and steps filtered.

    Raises:
        ValueError: ``target`` is outside ``[0, 1]``, ``margins`` is empty, or a rollout has
            no ``filtered_key`` entry or ``violated`` gives no per-episode flag.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> risk = torch.linspace(0, 1, 20).reshape(4, 5)  # a stand-in env: 4 episodes, 5 steps
        >>> def make_filter(margin):  # it takes over where the risk is above 1 - margin
        ...     return lambda td: td.set("filtered", td["risk"] > 1 - margin)
        >>> def rollout(policy):
        ...     return policy(TensorDict(risk=risk, batch_size=[4, 5]))
        >>> def violated(rollout):  # an episode violates where risk > 0.7 went unfiltered
        ...     return ((rollout["risk"] > 0.7) & ~rollout["filtered"]).any(-1)
        >>> choice = choose_switch_margin(
        ...     make_filter, rollout, violated, target=0.25, margins=[0.0, 0.25, 0.3])
        >>> choice.switch_margin, [trial.violations for trial in choice.trials]
        (0.25, [2, 1, 0])
    """
    if not 0.0 <= target <= 1.0:
        raise ValueError(f"target must be a violation rate in [0, 1], got {target}.")
    if not margins:
        raise ValueError("margins is empty: give at least one switch margin to try.")
    trials = []
    for margin in sorted(margins):
        episodes = rollout(make_filter(margin))
        if filtered_key not in episodes.keys(True):
            raise ValueError(
                f"the rollout has no {filtered_key!r} entry (keys {list(episodes.keys())}): "
                "roll the filter out itself, or name its entry with filtered_key."
            )
        flags = violated(episodes)
        if flags.dim() != 1:
            raise ValueError(
                f"violated must give one flag per episode, got shape {tuple(flags.shape)}."
            )
        filtered = episodes[filtered_key].float().mean().item()
        trials.append(MarginTrial(float(margin), int(flags.sum()), len(flags), filtered))
    meeting = [trial.switch_margin for trial in trials if trial.violation_rate <= target]
    return SwitchMarginChoice(meeting[0] if meeting else None, target, tuple(trials))
