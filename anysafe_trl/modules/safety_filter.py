"""The least-restrictive runtime safety filter, as a policy-side TensorDict module."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

if TYPE_CHECKING:
    from anysafe_trl.calibration import CalibrationResult
    from anysafe_trl.objectives import SafetyNetworks
    from anysafe_trl.transforms import LatentTracker
    from anysafe_trl.world_models import RSSMWorldModel

__all__ = ["LeastRestrictiveFilter", "latent_safety_filter"]


class LeastRestrictiveFilter(TensorDictModuleBase):
    """Run a task policy, and replace its action by the fallback's when it is unsafe.

    The task action ``a_task`` is executed when ``Q(z, a_task; c) > threshold + switch_margin``
    and the fallback action ``pi_safe(z; c)`` otherwise. The check uses the critic on the task
    action rather than ``V(f(z, a_task); c)``: it needs no world-model step, and ``Q(z, a; c)``
    already is the value of taking ``a`` and then acting safely. A value that is NaN or
    infinite counts as unsafe, and where the fallback's own action is not finite either (a NaN
    latent), ``stop_action`` is executed instead (fail safe: no NaN reaches the env).

    Being a policy module (not an inverse env transform), the action it writes is the one the
    env executes and collectors record. It writes:

    - ``action_key``: the executed action;
    - ``task_action_key``: what the task policy proposed;
    - ``value_key``: ``Q(z, a_task; c)``;
    - ``filtered_key``: ``True`` where the fallback took over.

    Args:
        task_policy: any TensorDict policy writing ``action_key``.
        actor: the fallback policy ``pi_safe(z; c)`` writing ``action_key``.
        critic: the safety critic writing ``"state_action_value"`` from ``action_key``.
        threshold: the calibrated ``delta`` (a number, or a
            [`CalibrationResult`][anysafe_trl.calibration.CalibrationResult]): values at or below it
            are unsafe.
        switch_margin: extra margin above the threshold before the task policy is trusted.
        constraint: an optional fixed constraint representation ``c``, one for all
            (``[constraint_dim]``) or one per env (``[*batch, constraint_dim]``), written under
            ``constraint_key`` before each call; otherwise ``c`` is read from the input.
        constraint_key: key of ``c``.
        action_key: key of the executed action.
        task_action_key: key the task action is written to.
        value_key: key the safety value is written to.
        filtered_key: key the switch flag is written to.
        stop_action: the action executed where the fallback's action is NaN or infinite
            (``[action_dim]``); zeros (the centre of a ``[-1, 1]`` action box) by default.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> task = TensorDictModule(lambda z: torch.ones(*z.shape[:-1], 1), ["latent"], ["action"])
        >>> brake = TensorDictModule(
        ...     lambda z, c: -torch.ones(*z.shape[:-1], 1), ["latent", "constraint"], ["action"])
        >>> # a critic under which an action is safe iff the latent's first entry is positive
        >>> critic = TensorDictModule(
        ...     lambda z, a, c: z[..., :1], ["latent", "action", "constraint"],
        ...     ["state_action_value"])
        >>> shield = LeastRestrictiveFilter(task, brake, critic, threshold=0.0,
        ...                                 constraint=torch.zeros(2))
        >>> out = shield(TensorDict(latent=torch.tensor([[1.0], [-1.0], [float("nan")]]),
        ...                         batch_size=[3]))
        >>> out["action"].squeeze(-1).tolist(), out["filtered"].squeeze(-1).tolist()
        ([1.0, -1.0, -1.0], [False, True, True])
        >>> confused = TensorDictModule(
        ...     lambda z, c: z[..., :1] * float("nan"), ["latent", "constraint"], ["action"])
        >>> stopping = LeastRestrictiveFilter(task, confused, critic, threshold=0.0,
        ...                                   constraint=torch.zeros(2))
        >>> stopping(TensorDict(latent=torch.tensor([[float("nan")]]), batch_size=[1]))["action"]
        tensor([[0.]])
    """

    def __init__(
        self,
        task_policy: Callable[[TensorDictBase], TensorDictBase],
        actor: TensorDictModuleBase,
        critic: TensorDictModuleBase,
        *,
        threshold: float | CalibrationResult,
        switch_margin: float = 0.0,
        constraint: torch.Tensor | None = None,
        constraint_key: str = "constraint",
        action_key: str = "action",
        task_action_key: str = "task_action",
        value_key: str = "safety_value",
        filtered_key: str = "filtered",
        stop_action: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        threshold = getattr(threshold, "delta", threshold)
        if not torch.isfinite(torch.tensor(float(threshold))):
            raise ValueError(f"LeastRestrictiveFilter: threshold must be finite, got {threshold}.")
        if constraint is not None and constraint.ndim < 1:
            raise ValueError(
                "LeastRestrictiveFilter: constraint must be [constraint_dim] or "
                f"[*batch, constraint_dim], got shape {tuple(constraint.shape)}."
            )
        self.task_policy = task_policy
        self.actor = actor
        self.critic = critic
        self.threshold = float(threshold)
        self.switch_margin = float(switch_margin)
        self.register_buffer("constraint", None if constraint is None else constraint.clone())
        if stop_action is not None and (stop_action.ndim != 1 or not stop_action.isfinite().all()):
            raise ValueError(
                "LeastRestrictiveFilter: stop_action must be one finite [action_dim] vector, got "
                f"{stop_action.tolist()}."
            )
        self.register_buffer("stop_action", None if stop_action is None else stop_action.clone())
        self.constraint_key = constraint_key
        self.action_key = action_key
        self.task_action_key = task_action_key
        self.value_key = value_key
        self.filtered_key = filtered_key
        self.in_keys = sorted(
            {*getattr(task_policy, "in_keys", []), *actor.in_keys, *critic.in_keys}
            - {action_key}
            - ({constraint_key} if constraint is not None else set()),
            key=str,
        )
        self.out_keys = [action_key, task_action_key, value_key, filtered_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the executed action, the task action, its safety value and the switch flag."""
        if self.constraint is not None:
            try:
                constraint = self.constraint.expand(*tensordict.batch_size, -1)
            except RuntimeError as err:
                raise ValueError(
                    f"LeastRestrictiveFilter: constraint of shape {tuple(self.constraint.shape)} "
                    f"does not fit a batch of {tuple(tensordict.batch_size)}."
                ) from err
            tensordict.set(self.constraint_key, constraint.to(tensordict.device))
        elif self.constraint_key not in tensordict.keys():
            raise KeyError(
                f"LeastRestrictiveFilter: no constraint given and no {self.constraint_key!r} in "
                "the input."
            )
        task_action = self.task_policy(tensordict.clone(False)).get(self.action_key)
        proposal = tensordict.clone(False).set(self.action_key, task_action)
        value = self.critic(proposal).get("state_action_value")
        trusted = torch.isfinite(value) & (value > self.threshold + self.switch_margin)
        fallback = self.actor(tensordict.clone(False)).get(self.action_key)
        stop = torch.zeros_like(fallback) if self.stop_action is None else self.stop_action
        finite = fallback.isfinite().all(-1, keepdim=True)
        fallback = torch.where(finite, fallback, stop.to(fallback).expand_as(fallback))
        action = torch.where(trusted, task_action, fallback)
        tensordict.set(self.task_action_key, task_action)
        tensordict.set(self.value_key, value)
        tensordict.set(self.filtered_key, ~trusted)
        tensordict.set(self.action_key, action)
        return tensordict


def latent_safety_filter(
    task_policy: Callable[[TensorDictBase], TensorDictBase],
    constraint_observation: TensorDictBase,
    *,
    world_model: str | os.PathLike | RSSMWorldModel,
    networks: str | os.PathLike | SafetyNetworks,
    calibration: str | os.PathLike | CalibrationResult,
    switch_margin: float = 0.0,
    imagined_horizon: int = 0,
    projector: str | os.PathLike | torch.nn.Module | None = None,
    fallback_candidates: torch.Tensor | None = None,
) -> tuple[LatentTracker, LeastRestrictiveFilter]:
    """A filter for a real env from saved parts and one constraint image.

    The constraint observation (an image of what must not happen, plus proprioception if the
    world model reads it) is encoded with
    [`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single]; the filter is
    conditioned on that latent (AnySafe's default ``Z x Z`` conditioning) and uses the calibrated
    ``delta``. The task action is checked with the trained critic ``Q(z, a; z_c)``, or, with
    ``imagined_horizon`` steps, with [`ImaginedFallbackValue`][]: the lowest margin
    ``l(z; z_c)`` (from ``projector``) along the world model's imagination of the task action
    followed by the fallback. With ``fallback_candidates``, the fallback is the
    [`CriticRefinedActor`][anysafe_trl.modules.CriticRefinedActor] of the trained actor: its
    action or the candidate the critic values higher. The imagined check rolls out the same
    fallback that the filter executes.

    Args:
        task_policy: the policy to filter.
        constraint_observation: ``"pixels"`` ``uint8 [3, H, W]`` (and ``"proprio"``), unbatched.
        world_model: a world model or its checkpoint.
        networks: trained safety networks or their checkpoint
            ([`train_reach_avoid`][anysafe_trl.objectives.train_reach_avoid]).
        calibration: the calibration result or its file.
        switch_margin: see [`LeastRestrictiveFilter`][].
        imagined_horizon: 0 checks with the critic; ``H >= 1`` with the lowest margin along
            ``H`` imagined steps.
        projector: the failure projector (or its checkpoint) of the margin; needed with
            ``imagined_horizon``.
        fallback_candidates: ``[K, action_dim]`` actions the fallback may take instead of the
            actor's where the critic values one higher; the actor alone if ``None``.

    Returns:
        The [`LatentTracker`][anysafe_trl.transforms.LatentTracker] to append to the real env, and
        the filter to roll it out with.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from anysafe_trl.calibration import CalibrationResult
        >>> from anysafe_trl.tasks.dubins import DubinsCarEnv
        >>> from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
        >>> from anysafe_trl.objectives import SafetyNetworks
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> sizes = dict(hidden=(16,), constraint_embed=8)
        >>> networks = SafetyNetworks(make_constraint_actor(12, 12, 1, **sizes),
        ...                           make_constraint_critic(12, 12, 1, **sizes), {})
        >>> calibration = CalibrationResult.fit(
        ...     torch.linspace(-1, 0, 99), alpha=0.1, eps=0.5, split="demo", projector="none")
        >>> env = DubinsCarEnv(num_envs=2, seed=0)
        >>> constraint = env.reset()[0].select("pixels", "proprio")  # an image of the car
        >>> go_straight = lambda td: td.set("action", torch.zeros(2, 1))
        >>> tracker, shield = latent_safety_filter(
        ...     go_straight, constraint, world_model=model, networks=networks,
        ...     calibration=calibration)
        >>> rollout = TransformedEnv(env, tracker).rollout(5, shield)
        >>> sorted(key for key in ("filtered", "task_action", "safety_value") if key in rollout)
        ['filtered', 'safety_value', 'task_action']
    """
    # Imported here: these modules import anysafe_trl.modules themselves.
    from anysafe_trl.calibration import CalibrationResult
    from anysafe_trl.modules.imagined_value import ImaginedFallbackValue
    from anysafe_trl.modules.projector import similarity_margin
    from anysafe_trl.modules.projector_training import load_projector
    from anysafe_trl.modules.refined_actor import CriticRefinedActor
    from anysafe_trl.objectives import SafetyNetworks, load_safety_networks
    from anysafe_trl.transforms import LatentTracker
    from anysafe_trl.world_models import load_world_model

    if not isinstance(world_model, torch.nn.Module):
        world_model = load_world_model(world_model)
    if not isinstance(networks, SafetyNetworks):
        networks = load_safety_networks(networks)
    if not isinstance(calibration, CalibrationResult):
        calibration = CalibrationResult.load(calibration)
    if constraint_observation.batch_dims != 0:
        raise ValueError(
            "latent_safety_filter: constraint_observation must be one unbatched observation, "
            f"got batch size {tuple(constraint_observation.batch_size)}."
        )
    critic = networks.critic
    fallback = networks.actor
    if fallback_candidates is not None:
        fallback = CriticRefinedActor(networks.actor, networks.critic, fallback_candidates)
    if imagined_horizon:
        if projector is None:
            raise ValueError(
                "latent_safety_filter: imagined_horizon needs the projector of the margin."
            )
        if not isinstance(projector, torch.nn.Module):
            projector = load_projector(projector)
        margin = similarity_margin(projector, constraint_key="constraint")
        # The imagination rolls out the fallback that runs, refined or not.
        critic = ImaginedFallbackValue(world_model, fallback, margin, horizon=imagined_horizon)
    with torch.no_grad():
        constraint = world_model.encode_single(constraint_observation.unsqueeze(0))["latent"][0]
    shield = LeastRestrictiveFilter(
        task_policy,
        fallback,
        critic,
        threshold=calibration,
        switch_margin=switch_margin,
        constraint=constraint,
    )
    return LatentTracker(world_model), shield
