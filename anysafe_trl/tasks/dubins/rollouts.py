"""Closed-loop checks in the true Dubins env: does a car ever enter its failure disk?"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

from anysafe_trl.tasks.dubins.env import DubinsCarEnv

__all__ = ["check_rollouts"]


def check_rollouts(
    env: DubinsCarEnv,
    policy: Callable[[TensorDictBase], TensorDictBase],
    start_states: torch.Tensor,
    centres: torch.Tensor,
    eps: float,
    *,
    max_steps: int | None = None,
) -> TensorDict:
    """Roll a policy out in the true env from given starts and check each car against its disk.

    The check is in discrete time, on the states the env visits: a car fails if at some step
    ``|xy - centre| <= eps``. A state that is NaN or infinite (a policy that output NaN) counts
    as a failure at distance 0: nothing unknown is scored safe. An episode ends when the car
    leaves the arena or at the step limit; what happens after is ignored.

    Args:
        env: the environment; its batch size is the number of rollouts.
        policy: reads the env's observations and writes ``"action"``, like any TorchRL policy.
        start_states: ``(x, y, theta)`` starts of shape ``[num_envs, 3]``.
        centres: failure disk centres of shape ``[num_envs, 2]``.
        eps: failure disk radius.
        max_steps: steps to simulate; ``env.params.max_steps`` by default.

    Returns:
        A tensordict of batch ``[num_envs]`` with ``"failed"``, ``"failure_step"`` (first step
        inside the disk, ``-1`` if never), ``"min_distance"`` (smallest ``|xy - centre|`` over the
        episode), ``"steps"`` (episode length) and ``"left_arena"``.

    Examples:
        >>> import torch
        >>> env = DubinsCarEnv(num_envs=2, from_pixels=False)
        >>> straight = lambda td: td.set("action", torch.zeros(2, 1))
        >>> starts = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.0, 3.14159]])
        >>> result = check_rollouts(env, straight, starts, torch.zeros(2, 2), eps=0.5, max_steps=20)
        >>> result["failed"].tolist(), result["failure_step"].tolist()
        ([True, False], [10, -1])
    """
    batch = env.batch_size
    if start_states.shape != (*batch, 3):
        raise ValueError(
            f"check_rollouts: start_states must have shape {(*batch, 3)}, "
            f"got {tuple(start_states.shape)}."
        )
    if centres.shape != (*batch, 2):
        raise ValueError(
            f"check_rollouts: centres must have shape {(*batch, 2)}, got {tuple(centres.shape)}."
        )
    if not eps > 0:
        raise ValueError(f"check_rollouts: eps must be positive, got {eps}.")
    steps = max_steps if max_steps is not None else env.params.max_steps
    initial = env.reset(
        TensorDict(state=start_states, batch_size=batch, device=env.device), set_state=True
    )
    rollout = env.rollout(
        steps, policy, tensordict=initial, auto_reset=False, break_when_any_done=False
    )
    done = rollout["next", "done"].squeeze(-1)
    in_episode = (done.cumsum(-1) - done.int()) == 0  # transitions before the first done
    states = torch.cat((initial["state"][..., None, :], rollout["next", "state"]), -2)
    visited = torch.cat((torch.ones_like(in_episode[..., :1]), in_episode), -1)
    distance = (states[..., :2] - centres.to(states.device)[..., None, :]).norm(dim=-1)
    distance = distance.masked_fill(~torch.isfinite(states).all(-1), 0.0)  # unknown: failed
    distance = distance.masked_fill(~visited, float("inf"))
    inside = distance <= eps
    failed = inside.any(-1)
    first = torch.where(
        failed, inside.int().argmax(-1), torch.full_like(failed, -1, dtype=torch.int64)
    )
    return TensorDict(
        failed=failed,
        failure_step=first,
        min_distance=distance.amin(-1),
        steps=in_episode.sum(-1),
        left_arena=(rollout["next", "terminated"].squeeze(-1) & in_episode).any(-1),
        batch_size=batch,
    )
