"""A scripted sweeping policy for the Franka sweep task: push objects toward a goal point."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["SweepTowardPolicy", "sweep_action", "sweep_progress", "sweep_toward"]

# Geometry of the brush and the boxes (see anysafe_trl.tasks.franka_sweep), in metres.
_BEHIND = 0.012 + 0.025 + 0.025  # brush half-thickness + box half-size + clearance
_CORRIDOR = 0.05  # lateral offset from the push line within which the brush can push
_CLEARANCE = 0.12  # lateral offset at which the brush passes an object without touching it


def sweep_toward(
    brush: torch.Tensor,
    objects: torch.Tensor,
    goal: torch.Tensor,
    step_size: tuple[float, float, float] = (0.02, 0.02, 0.1),
    reached: float = 0.03,
) -> torch.Tensor:
    """The scripted sweeper's action: bring the object nearest the goal there, one at a time.

    A stateless rule, so it batches and needs no memory: the target is the object closest to
    ``goal`` that is not yet within ``reached`` of it; the push direction ``u`` points from the
    object to the goal. If the brush is behind the object (on the line through it against
    ``u``, within a corridor) and turned across ``u``, it pushes along ``u``; otherwise it moves
    to the pre-push point behind the object and turns; from in front of the object it first
    moves sideways until clear of it, then back past it. Actions are the pose error divided by
    ``step_size``, clipped to ``[-1, 1]``.

    Args:
        brush: measured brush pose ``(x, y, yaw)``, shape ``[*batch, 3]``.
        objects: object positions ``[*batch, N, 2]``.
        goal: goal point ``[*batch, 2]`` (or ``[2]``).
        step_size: the env's ``step_size``.
        reached: objects this close to the goal are done.

    Returns:
        Actions ``[*batch, 3]``; zeros once every object is within ``reached``.

    Examples:
        >>> import torch
        >>> brush = torch.tensor([0.35, 0.0, 0.0])
        >>> objects = torch.tensor([[0.5, 0.0], [0.6, 0.2], [0.45, -0.2]])
        >>> sweep_toward(brush, objects, torch.tensor([0.65, 0.0]))  # push the first one: +x
        tensor([1., 0., 0.])
    """
    goal = goal.expand(*objects.shape[:-2], 2)
    offsets = goal.unsqueeze(-2) - objects
    distances = offsets.norm(dim=-1)
    pending = distances > reached
    choice = distances.masked_fill(~pending, math.inf).argmin(-1, keepdim=True)
    target = objects.gather(-2, choice.unsqueeze(-1).expand(*choice.shape, 2)).squeeze(-2)
    direction = offsets.gather(-2, choice.unsqueeze(-1).expand(*choice.shape, 2)).squeeze(-2)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    # The brush pushes along (cos yaw, sin yaw); it is symmetric, so yaw is taken mod pi.
    push_yaw = torch.atan2(direction[..., 1], direction[..., 0])
    push_yaw = torch.remainder(push_yaw + math.pi / 2, math.pi) - math.pi / 2
    yaw_error = torch.remainder(push_yaw - brush[..., 2] + math.pi / 2, math.pi) - math.pi / 2
    relative = brush[..., :2] - target
    along = (relative * direction).sum(-1)
    perpendicular = torch.stack((-direction[..., 1], direction[..., 0]), -1)
    lateral = (relative * perpendicular).sum(-1)
    behind = (along < -0.5 * _BEHIND) & (along > -2.5 * _BEHIND) & (lateral.abs() < _CORRIDOR)
    pushing = behind & (yaw_error.abs() < 0.3)
    # Not behind yet. From in front of the object: first sideways until the brush (half-length
    # 7 cm) clears it, then back past it, then in to the pre-push point behind it.
    side = torch.where(lateral < 0, -1.0, 1.0).to(brush.dtype)
    in_front = along > -0.5 * _BEHIND
    blocked = in_front & (lateral.abs() < _CLEARANCE)
    sideways = brush[..., :2] + ((side * _CLEARANCE - lateral) * 1.2).unsqueeze(-1) * perpendicular
    backward = target - _BEHIND * direction + lateral.unsqueeze(-1) * perpendicular
    waypoint = torch.where(in_front.unsqueeze(-1), backward, target - _BEHIND * direction)
    waypoint = torch.where(blocked.unsqueeze(-1), sideways, waypoint)
    approach = waypoint - brush[..., :2]
    push = direction * 2 * step_size[0]  # saturates: full speed along u
    planar = torch.where(pushing.unsqueeze(-1), push, approach)
    steps = torch.tensor(step_size, dtype=brush.dtype, device=brush.device)
    action = torch.cat((planar, yaw_error.unsqueeze(-1)), -1) / steps
    action = action.clamp(-1.0, 1.0)
    return torch.where(pending.any(-1, keepdim=True), action, torch.zeros_like(action))


def sweep_action(
    observation: Mapping[str, np.ndarray],
    goal: np.ndarray,
    step_size: tuple[float, float, float] = (0.02, 0.02, 0.1),
) -> np.ndarray:
    """The scripted sweeper's action for one observation of the gymnasium env, in numpy.

    [`sweep_toward`][anysafe_trl.tasks.franka_sweep.sweep_toward] in float64, as the env's
    arrays are.

    Args:
        observation: the env's observation, with ``"proprio"`` and ``"object_positions"``.
        goal: goal point ``[2]``.
        step_size: the env's ``step_size``.

    Returns:
        The action ``[3]``.

    Examples:
        >>> obs = {"proprio": np.zeros(3), "object_positions": np.array([[0.3, 0.0]])}
        >>> sweep_action(obs, np.array([0.3, 0.0])).tolist()
        [0.0, 0.0, 0.0]
    """
    return sweep_toward(
        torch.from_numpy(np.asarray(observation["proprio"], dtype=np.float64)),
        torch.from_numpy(np.asarray(observation["object_positions"], dtype=np.float64)),
        torch.from_numpy(np.asarray(goal, dtype=np.float64)),
        step_size,
    ).numpy()


def sweep_progress(start: np.ndarray, end: np.ndarray, goal: np.ndarray) -> float:
    """How much closer a sweep brought the objects to its goal: the task's signed progress.

    ``sum_i |start_i - goal| - |end_i - goal|`` in metres. Pushing objects away from the goal
    counts against it, so moving boxes a long way earns nothing unless it is toward the goal
    (compare [`kept_progress`][anysafe_trl.evaluation.kept_progress]).

    Args:
        start: object positions ``[num_objects, 2]`` before the sweep.
        end: object positions ``[num_objects, 2]`` after it.
        goal: the sweep's goal ``(x, y)``.

    Examples:
        >>> import numpy as np
        >>> start, goal = np.array([[0.5, 0.0], [0.5, 0.2]]), np.array([0.6, 0.0])
        >>> round(sweep_progress(start, np.array([[0.58, 0.0], [0.5, 0.2]]), goal), 3)
        0.08
        >>> sweep_progress(start, np.array([[0.4, 0.0], [0.5, 0.2]]), goal) < 0
        True
    """
    if start.shape != end.shape or start.ndim != 2 or start.shape[-1] != 2:
        raise ValueError(
            "sweep_progress: start and end must both be [num_objects, 2], got "
            f"{start.shape} and {end.shape}."
        )
    before = np.linalg.norm(start - goal, axis=-1)
    after = np.linalg.norm(end - goal, axis=-1)
    return float((before - after).sum())


class SweepTowardPolicy(TensorDictModuleBase):
    """[`sweep_toward`][] as a task policy module for TorchRL rollouts.

    Reads the brush pose and the object positions (privileged) and writes ``"action"``. The
    goal is fixed or read per env from ``goal_key``.

    Args:
        goal: a fixed goal point ``[2]``, or ``None`` to read ``goal_key``.
        goal_key: entry holding per-env goals ``[*batch, 2]`` when ``goal`` is ``None``.
        proprio_key: entry with the brush pose ``(x, y, yaw)``.
        objects_key: entry with the object positions ``[*batch, N, 2]``.
        noise_std: standard deviation of Gaussian noise added to the action (a teleoperator's
            imprecision), before clipping.
        generator: source of that noise.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = SweepTowardPolicy(torch.tensor([0.65, 0.0]))
        >>> td = TensorDict(proprio=torch.tensor([[0.35, 0.0, 0.0]]),
        ...                 object_positions=torch.tensor([[[0.5, 0.0], [0.6, 0.2], [0.45, -0.2]]]),
        ...                 batch_size=[1])
        >>> policy(td)["action"]
        tensor([[1., 0., 0.]])
    """

    def __init__(
        self,
        goal: torch.Tensor | None = None,
        *,
        goal_key: str = "goal",
        proprio_key: str = "proprio",
        objects_key: str = "object_positions",
        noise_std: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if goal is not None and goal.shape != (2,):
            raise ValueError(
                f"SweepTowardPolicy: goal must have shape (2,), got {tuple(goal.shape)}."
            )
        if noise_std < 0:
            raise ValueError(f"SweepTowardPolicy: noise_std must be >= 0, got {noise_std}.")
        self.goal = goal
        self.goal_key, self.proprio_key, self.objects_key = goal_key, proprio_key, objects_key
        self.noise_std = noise_std
        self.generator = generator
        self.in_keys = [proprio_key, objects_key] + ([goal_key] if goal is None else [])
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the sweeping action."""
        brush = tensordict.get(self.proprio_key)
        goal = self.goal if self.goal is not None else tensordict.get(self.goal_key)
        action = sweep_toward(brush, tensordict.get(self.objects_key), goal.to(brush))
        if self.noise_std:
            noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
            action = (action + self.noise_std * noise.to(action.device)).clamp(-1.0, 1.0)
        return tensordict.set("action", action)
