"""The rows of an offline dataset split, from episodes of equal length."""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["episode_rows"]


def episode_rows(
    states: torch.Tensor, actions: torch.Tensor, *, first_episode: int = 0
) -> TensorDict:
    """One split's rows, in episode order, from the states and actions of its episodes.

    The rows hold what `OfflineDataset` and the world model read: each episode's ``T + 1``
    states, the action taken before each (zeros before the first), ``is_init`` at its first
    row, ``truncated`` at its last (no episode terminates), and its index and step. Add the
    rendered ``"pixels"`` and any privileged entries to the result.

    Args:
        states: ``[E, T + 1, ...]`` the states of ``E`` episodes of ``T`` steps.
        actions: ``[E, T, A]`` the actions between them.
        first_episode: index of the first episode (the episodes of earlier splits come first).

    Returns:
        ``[E * (T + 1)]`` rows with ``"state"``, ``"prev_action"``, ``"is_init"``,
        ``"terminated"``, ``"truncated"``, ``"episode"`` and ``"step"``.

    Raises:
        ValueError: the actions do not match the states' episodes and steps.

    Examples:
        >>> rows = episode_rows(torch.zeros(2, 4, 1), torch.ones(2, 3, 1), first_episode=5)
        >>> rows.shape, rows["episode"].tolist()
        (torch.Size([8]), [5, 5, 5, 5, 6, 6, 6, 6])
        >>> rows["prev_action"][:4, 0].tolist(), rows["truncated"][:4, 0].tolist()
        ([0.0, 1.0, 1.0, 1.0], [False, False, False, True])
    """
    count, length = states.shape[:2]
    if actions.dim() < 3 or actions.shape[:2] != (count, length - 1):
        raise ValueError(
            f"episode_rows: actions must be [E, T, A] = [{count}, {length - 1}, A] for states "
            f"{list(states.shape)}, got {list(actions.shape)}."
        )
    step = torch.arange(length).repeat(count)
    first_action = torch.zeros(count, 1, *actions.shape[2:], dtype=actions.dtype)
    return TensorDict(
        state=states.flatten(0, 1),
        prev_action=torch.cat((first_action, actions), 1).flatten(0, 1),
        is_init=(step == 0)[:, None],
        terminated=torch.zeros(len(step), 1, dtype=torch.bool),
        truncated=(step == length - 1)[:, None],
        episode=first_episode + torch.arange(count).repeat_interleave(length),
        step=step,
        batch_size=[len(step)],
    )
