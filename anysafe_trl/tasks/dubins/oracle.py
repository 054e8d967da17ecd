"""A ground-truth oracle: the least-restrictive filter with the exact avoid value."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from anysafe_trl.tasks.dubins.env import DubinsCarParams, dubins_step
from anysafe_trl.tasks.dubins.ground_truth import AvoidSet

__all__ = ["GroundTruthFilter"]


class GroundTruthFilter(TensorDictModuleBase):
    """The least-restrictive safety filter on the car's true state, with the exact value.

    At each step it passes the task action ``a`` if the ground-truth value of the state it leads
    to is above ``switch_margin``, ``V(f(x, a)) > m`` (``f``: the env's own Euler step,
    [`dubins_step`][anysafe_trl.tasks.dubins.dubins_step]), and otherwise executes whichever of
    ``candidates`` evenly spaced turn rates in ``[-1, 1]`` leads to the highest value. With an
    exact value and ``m = 0`` no filter that keeps every car out of the disk intervenes later
    or drives closer: its minimum distance to the constraint is the floor for any safe filter's
    on the same starts, and its steps filtered the floor for interventions. With
    [`EulerAvoidSet`][anysafe_trl.tasks.dubins.EulerAvoidSet], whose escape manoeuvres are full
    turns, the candidates must include ``-1`` and ``1`` (any odd count does) for a safe state
    to stay safe.

    It writes what [`LeastRestrictiveFilter`][anysafe_trl.modules.LeastRestrictiveFilter]
    writes: the action, ``"filtered"`` and ``"safety_value"`` (here ``V(f(x, a_task))``, in
    metres beyond the disk).

    Args:
        task_policy: the nominal policy, writing ``action_key``.
        truth: the ground-truth avoid set of the failure disks.
        centres: ``[num_envs, 2]`` the disk centre of each car.
        params: the car's parameters (the env's).
        candidates: turn rates tried by the fallback, at least 2.
        switch_margin: the value at or below which the task action is replaced.
        state_key: key of the true ``(x, y, theta)`` state.
        action_key: key of the action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.tasks.dubins import ConstantTurnPolicy, EulerAvoidSet
        >>> params = DubinsCarParams()
        >>> truth = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
        >>> oracle = GroundTruthFilter(ConstantTurnPolicy(0.0), truth, torch.zeros(2, 2), params)
        >>> # the first car is at the last escape point heading at the disk, the second far away
        >>> td = TensorDict(state=torch.tensor([[-1.06, 0.0, 0.0], [-1.4, 1.4, 0.0]]),
        ...                 batch_size=[2])
        >>> out = oracle(td)
        >>> out["filtered"].squeeze(-1).tolist(), out["action"].abs().squeeze(-1).tolist()
        ([True, False], [1.0, 0.0])
    """

    def __init__(
        self,
        task_policy: TensorDictModuleBase,
        truth: AvoidSet,
        centres: torch.Tensor,
        params: DubinsCarParams,
        *,
        candidates: int = 21,
        switch_margin: float = 0.0,
        state_key: str = "state",
        action_key: str = "action",
    ) -> None:
        super().__init__()
        if centres.ndim != 2 or centres.shape[-1] != 2:
            raise ValueError(
                "GroundTruthFilter: centres must have shape [num_envs, 2], got "
                f"{tuple(centres.shape)}."
            )
        if candidates < 2:
            raise ValueError(f"GroundTruthFilter: candidates must be >= 2, got {candidates}.")
        self.task_policy = task_policy
        self.truth = truth
        self.params = params
        self.switch_margin = float(switch_margin)
        self.register_buffer("centres", centres.clone())
        self.register_buffer("turns", torch.linspace(-1.0, 1.0, candidates)[:, None])
        self.state_key, self.action_key = state_key, action_key
        self.in_keys = sorted({state_key, *task_policy.in_keys}, key=str)
        self.out_keys = [action_key, "filtered", "safety_value"]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the task action where it keeps the car safe, the best candidate elsewhere."""
        task = self.task_policy(tensordict).get(self.action_key)
        state = tensordict.get(self.state_key)
        value = self.truth.value(dubins_step(state, task, self.params), self.centres)
        filtered = value <= self.switch_margin
        action = task.clone()
        if filtered.any():  # the candidates, only for the cars whose task action is unsafe
            count = len(self.turns)
            turns = self.turns[None].expand(int(filtered.sum()), -1, -1)
            next_states = dubins_step(
                state[filtered, None].expand(-1, count, -1), turns, self.params
            )
            centres = self.centres[filtered, None].expand(-1, count, -1)
            best = self.truth.value(next_states, centres).argmax(-1)
            action[filtered] = self.turns[best].to(action.dtype)
        return tensordict.update(
            {self.action_key: action, "filtered": filtered[:, None], "safety_value": value[:, None]}
        )
