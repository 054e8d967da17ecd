"""Pieces of the paper's Dubins evaluation protocol: a nominal task policy and safe starts."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from anysafe_trl.tasks.dubins.ground_truth import AvoidSet

__all__ = ["ConstantTurnPolicy", "PursuitPolicy", "sample_safe_starts"]


class ConstantTurnPolicy(TensorDictModuleBase):
    """A trivial reference policy: the same turn command at every step, whatever it sees.

    Driving straight (``turn=0``) or circling (``turn=1``: a 0.8 m turning radius) avoids many
    disks by chance; their safe rates are what the protocol gives for free, and a filter's
    safe rate means something only beside them.

    Args:
        turn: the turn command in ``[-1, 1]``.
        action_key: key the action is written to.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ConstantTurnPolicy(1.0)(TensorDict(batch_size=[2]))["action"].squeeze(-1).tolist()
        [1.0, 1.0]
    """

    def __init__(self, turn: float, *, action_key: str = "action") -> None:
        super().__init__()
        if not -1.0 <= turn <= 1.0:
            raise ValueError(f"ConstantTurnPolicy: turn must be in [-1, 1], got {turn}.")
        self.turn, self.action_key = float(turn), action_key
        self.in_keys, self.out_keys = [], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the constant action."""
        action = torch.full((*tensordict.batch_size, 1), self.turn, device=tensordict.device)
        return tensordict.set(self.action_key, action)


class PursuitPolicy(TensorDictModuleBase):
    """A nominal task policy that steers each car straight at a target (its constraint).

    ``a = clip(gain * wrap(bearing - theta), -1, 1)`` where ``bearing`` points from the car to
    its target. From a start facing the target it drives into the failure disk, so a safe
    rollout is the filter's doing (from a start facing away it may orbit the target, since
    the turning radius ``v / u_max`` is 0.8 m).

    Args:
        targets: ``[num_envs, 2]`` positions to steer at.
        gain: proportional gain on the heading error.
        state_key: key of the true ``(x, y, theta)`` state.
        action_key: key the action is written to.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = PursuitPolicy(torch.tensor([[0.0, 1.0], [0.0, -1.0]]))
        >>> td = TensorDict(state=torch.zeros(2, 3), batch_size=[2])
        >>> policy(td)["action"].squeeze(-1).tolist()  # turn left to the first, right to the second
        [1.0, -1.0]
    """

    def __init__(
        self,
        targets: torch.Tensor,
        *,
        gain: float = 2.0,
        state_key: str = "state",
        action_key: str = "action",
    ) -> None:
        super().__init__()
        if targets.ndim != 2 or targets.shape[-1] != 2:
            raise ValueError(
                f"PursuitPolicy: targets must have shape [num_envs, 2], got {tuple(targets.shape)}."
            )
        self.register_buffer("targets", targets.clone())
        self.gain = gain
        self.state_key, self.action_key = state_key, action_key
        self.in_keys, self.out_keys = [state_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the steering action."""
        state = tensordict.get(self.state_key)
        offset = self.targets.to(state.device) - state[..., :2]
        bearing = torch.atan2(offset[..., 1], offset[..., 0])
        error = torch.remainder(bearing - state[..., 2] + math.pi, 2 * math.pi) - math.pi
        action = (self.gain * error).clamp(-1.0, 1.0).unsqueeze(-1)
        return tensordict.set(self.action_key, action)


def sample_safe_starts(
    truth: AvoidSet,
    centres: torch.Tensor,
    *,
    half_width: float = 1.1,
    facing: float | None = None,
    generator: torch.Generator | None = None,
    max_rounds: int = 1000,
) -> torch.Tensor:
    """One ground-truth-safe start state per centre, uniform over the safe part of the square.

    Args:
        truth: the ground-truth avoid set.
        centres: ``[N, 2]`` failure-disk centres.
        half_width: starts are drawn in ``[-half_width, half_width]^2``.
        facing: if given, each start heads at its centre up to a uniform error in
            ``[-facing, facing]`` (so a task policy that keeps going hits the disk); any heading
            if ``None``.
        generator: random generator of the draws.
        max_rounds: give up after this many rejection rounds.

    Returns:
        ``[N, 3]`` starts with ``truth.is_safe(start, centre)``.

    Examples:
        >>> import torch
        >>> from anysafe_trl.tasks.dubins import EulerAvoidSet
        >>> truth = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
        >>> starts = sample_safe_starts(truth, torch.zeros(8, 2), generator=torch.Generator())
        >>> bool(truth.is_safe(starts, torch.zeros(8, 2)).all())
        True
    """
    starts = torch.empty(len(centres), 3)
    missing = torch.ones(len(centres), dtype=torch.bool)
    for _ in range(max_rounds):
        count = int(missing.sum())
        if count == 0:
            return starts
        draw = torch.rand(count, 3, generator=generator)
        draw[:, :2] = (2 * draw[:, :2] - 1) * half_width
        if facing is None:
            draw[:, 2] = (2 * draw[:, 2] - 1) * math.pi
        else:
            offset = centres[missing] - draw[:, :2]
            bearing = torch.atan2(offset[:, 1], offset[:, 0])
            draw[:, 2] = bearing + (2 * draw[:, 2] - 1) * facing
        safe = truth.is_safe(draw, centres[missing])
        index = missing.nonzero().squeeze(-1)[safe]
        starts[index] = draw[safe]
        missing[index] = False
    raise RuntimeError(
        f"sample_safe_starts: no safe start found for {int(missing.sum())} centres in "
        f"{max_rounds} rounds."
    )
