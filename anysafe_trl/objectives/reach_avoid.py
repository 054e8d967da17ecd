"""Reach-avoid (safety) Bellman targets for TorchRL's DDPG and TD3 losses."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import DDPGLoss, LossModule, TD3Loss
from torchrl.objectives.value import TD0Estimator

__all__ = [
    "DiscountSchedule",
    "ReachAvoidDDPGLoss",
    "ReachAvoidTD0Estimator",
    "ReachAvoidTD3Loss",
]


class ReachAvoidTD0Estimator(TD0Estimator):
    """One-step target of the discounted safety Bellman equation (min over time, not a sum).

    ``y = (1 - g) l + g min(l, V')`` with ``V' = Q_target(z', pi_target(z'))``; on terminated
    transitions ``y = l``; truncated ones bootstrap as usual. The margin ``l`` is read from the
    estimator's reward key (set it with ``loss.set_keys(reward="margin")``): by default the
    next state's margin ``("next", reward)`` as in the public reference, or with
    ``next_margin=False`` the current state's margin at the root, as in the Bellman equation
    ``V(z) = (1 - g) l(z) + g min(l(z), max_a V(f(z, a)))``.

    Plug it into `DDPGLoss` (``value_network=loss.actor_critic``) or
    `TD3Loss` (``value_network=None``, which computes ``V'`` itself)
    with ``loss.make_value_estimator(estimator)``.

    Args:
        gamma: the discount ``g`` in ``[0, 1)``.
        value_network: the actor-critic used for ``V'`` (``None`` for TD3).
        next_margin: read the next state's margin (``True``) or the current one's.
        **kwargs: passed to `TD0Estimator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> estimator = ReachAvoidTD0Estimator(gamma=0.5, value_network=None)
        >>> estimator.set_keys(reward="margin")
        >>> flags = torch.tensor([[False], [False], [True]])
        >>> step = TensorDict(margin=torch.ones(3, 1), done=flags, terminated=flags, batch_size=[3])
        >>> td = TensorDict(next=step, batch_size=[3])
        >>> estimator.value_estimate(td, next_value=torch.tensor([[3.0], [-2.0], [-2.0]]))
        tensor([[ 1.0000],
                [-0.5000],
                [ 1.0000]])
    """

    def __init__(
        self,
        *,
        gamma: float,
        value_network: TensorDictModuleBase | None,
        next_margin: bool = True,
        **kwargs: Any,
    ) -> None:
        if not 0.0 <= float(gamma) < 1.0:
            raise ValueError(f"ReachAvoidTD0Estimator: gamma must be in [0, 1), got {gamma}.")
        super().__init__(gamma=gamma, value_network=value_network, **kwargs)
        self.next_margin = next_margin

    def value_estimate(
        self,
        tensordict: TensorDictBase,
        target_params: TensorDictBase | None = None,
        next_value: torch.Tensor | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """The reach-avoid target ``y`` of each transition."""
        key = self.tensor_keys.reward
        margin = tensordict.get(("next", key) if self.next_margin else key)
        if next_value is None:
            next_value = self._next_value(tensordict, target_params, kwargs=kwargs)
        gamma = self.gamma.to(margin.device)
        target = (1 - gamma) * margin + gamma * torch.minimum(margin, next_value)
        done = tensordict.get(("next", self.tensor_keys.done))
        terminated = tensordict.get(("next", self.tensor_keys.terminated), default=done)
        return torch.where(terminated, margin, target)


class _ReachAvoidTarget:
    """What both reach-avoid losses add to their torchrl parent.

    The target stays reach-avoid, a batch without the keys the loss reads is refused with
    their names, and an optional penalty keeps the actor's ``tanh`` out of saturation.
    """

    def _use_saturation_penalty(self, weight: float, pre_squash_key: NestedKey) -> None:
        if weight < 0:
            raise ValueError(
                f"{type(self).__name__}: saturation_penalty must be >= 0, got {weight}."
            )
        if weight > 0 and pre_squash_key not in self.actor_network.out_keys:
            raise ValueError(
                f"{type(self).__name__}: saturation_penalty needs the actor to write its "
                f"output before tanh to {pre_squash_key!r}; it writes "
                f"{self.actor_network.out_keys} (make_constraint_actor writes "
                "'action_pre_squash'), or set pre_squash_key."
            )
        self.saturation_penalty = float(weight)
        self.pre_squash_key = pre_squash_key

    def _with_saturation_loss(self, actor_loss, tensordict: TensorDictBase):
        """``actor_loss(tensordict)``, with the saturation penalty added to its metadata.

        The penalty, ``saturation_penalty`` times the actor's mean squared output before
        ``tanh``, is read from the actor pass the actor loss makes (caught by a forward hook),
        so the actor runs once per batch.
        """
        if not self.saturation_penalty:
            return actor_loss(tensordict)
        outputs = []
        hook = self.actor_network.register_forward_hook(
            lambda module, args, output: outputs.append(output)
        )
        try:
            loss, metadata = actor_loss(tensordict)
        finally:
            hook.remove()
        pre_squash = outputs[-1].get(self.pre_squash_key)
        metadata["loss_actor_saturation"] = (
            self.saturation_penalty * pre_squash.pow(2).sum(-1).mean()
        )
        return loss, metadata

    def _reach_avoid_value_network(self) -> TensorDictModuleBase | None:
        raise NotImplementedError

    def _use_reach_avoid_target(self, gamma: float, margin_key: str, next_margin: bool) -> None:
        self.make_value_estimator(gamma=gamma, next_margin=next_margin)
        self.set_keys(reward=margin_key)

    def make_value_estimator(self, value_type: Any = None, **hyperparams: Any):
        """Set the reach-avoid target; torchrl's sum-of-rewards estimators are refused.

        Called without an estimator, as for any torchrl loss
        (``loss.make_value_estimator(gamma=0.99)``), it rebuilds [`ReachAvoidTD0Estimator`][]
        with the given settings and the current ones for the rest. An estimator instance or
        class must be a [`ReachAvoidTD0Estimator`][]: torchrl's TD(0), TD(lambda) or GAE
        estimators would train a discounted sum of margins, not their minimum over time.

        Args:
            value_type: ``None``, or a [`ReachAvoidTD0Estimator`][] instance or subclass.
            **hyperparams: the estimator's settings (``gamma``, ``next_margin``, ...).

        Raises:
            ValueError: ``value_type`` is another estimator (or a ``ValueEstimators`` member).
        """
        network = self._reach_avoid_value_network()
        if value_type is None:
            current = getattr(self, "_value_estimator", None)
            if isinstance(current, ReachAvoidTD0Estimator):
                hyperparams = {
                    "gamma": float(current.gamma),
                    "next_margin": current.next_margin,
                    **hyperparams,
                }
            value_type = ReachAvoidTD0Estimator(value_network=network, **hyperparams)
            hyperparams = {}
        elif isinstance(value_type, type) and issubclass(value_type, ReachAvoidTD0Estimator):
            hyperparams.setdefault("value_network", network)
        elif not isinstance(value_type, ReachAvoidTD0Estimator):
            raise ValueError(
                f"{type(self).__name__}.make_value_estimator: {value_type!r} is not a "
                "ReachAvoidTD0Estimator; it would learn a sum of margins instead of their "
                "minimum over time. Pass ReachAvoidTD0Estimator settings such as gamma=0.99."
            )
        LossModule.make_value_estimator(self, value_type, **hyperparams)
        self._value_estimator.set_keys(
            value=self.tensor_keys.state_action_value,
            reward=self.tensor_keys.reward,
            done=self.tensor_keys.done,
            terminated=self.tensor_keys.terminated,
        )
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The parent loss on a batch of transitions, once its keys are checked.

        With a ``saturation_penalty``, the output also holds ``"loss_actor_saturation"``.
        """
        self._check_inputs(tensordict)
        return super().forward(tensordict)

    def _check_inputs(self, tensordict: TensorDictBase) -> None:
        margin = self.tensor_keys.reward
        next_margin = getattr(self._value_estimator, "next_margin", True)
        critic = getattr(self, "qvalue_network", None) or self.value_network
        needed = [
            ("next", margin) if next_margin else margin,
            ("next", self.tensor_keys.done),
            *dict.fromkeys([*self.actor_network.in_keys, *critic.in_keys]),
            *(("next", key) for key in self.actor_network.in_keys if isinstance(key, str)),
        ]
        missing = [key for key in needed if tensordict.get(key, None) is None]
        if missing:
            raise KeyError(
                f"{type(self).__name__}: the batch lacks {missing}; it has "
                f"{sorted(map(str, tensordict.keys(True, True)))}. The margin is read from "
                f"{needed[0]!r}: write it with ConstraintRelabel or set margin_key."
            )


class ReachAvoidDDPGLoss(_ReachAvoidTarget, DDPGLoss):
    """`DDPGLoss` whose critic learns the safety value.

    The same loss as DDPG (critic regression and ``-Q(z, pi(z))`` for the actor) with the
    target of [`ReachAvoidTD0Estimator`][], reading the margin from ``margin_key``.
    ``make_value_estimator`` keeps that target (see `make_value_estimator`), and a batch
    without the margin, ``("next", "done")``, the action or the actor's inputs (at the root
    and under ``"next"``) fails with the missing keys named.

    Args:
        actor_network: the actor ``pi(z; c)``.
        value_network: the critic ``Q(z, a; c)``.
        gamma: the initial discount; 0.99 as in torchrl's DDPG (a [`DiscountSchedule`][]
            can change it).
        margin_key: key of the margin.
        next_margin: see [`ReachAvoidTD0Estimator`][].
        saturation_penalty: weight of the actor's squared output before ``tanh``, averaged
            over the batch and returned as ``"loss_actor_saturation"`` (sum every
            ``"loss_*"`` entry, as for any torchrl loss); 0 leaves it out. Where ``tanh``
            saturates, ``-Q(z, pi(z))`` has no gradient left and the actor can stay at one
            constant full action whatever the critic learns; the term pulls it back to where
            ``tanh`` still responds. It trains the actor only.
        pre_squash_key: where the actor writes that output
            ([`make_constraint_actor`][anysafe_trl.modules.make_constraint_actor] writes it).
        **kwargs: passed to `DDPGLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ValueOperator
        >>> actor = TensorDictModule(torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()),
        ...                          in_keys=["observation"], out_keys=["action"])
        >>> critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
        >>> from torchrl.objectives import SoftUpdate
        >>> loss = ReachAvoidDDPGLoss(actor, critic, gamma=0.9)
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 1),
        ...     next=TensorDict(observation=torch.randn(8, 3), margin=torch.randn(8, 1),
        ...                     done=torch.zeros(8, 1, dtype=torch.bool),
        ...                     terminated=torch.zeros(8, 1, dtype=torch.bool), batch_size=[8]),
        ...     batch_size=[8])
        >>> sorted(key for key in loss(batch).keys() if key.startswith("loss"))
        ['loss_actor', 'loss_value']
        >>> type(loss.make_value_estimator(gamma=0.99).value_estimator).__name__
        'ReachAvoidTD0Estimator'
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        value_network: TensorDictModuleBase,
        *,
        gamma: float = 0.99,
        margin_key: str = "margin",
        next_margin: bool = True,
        saturation_penalty: float = 0.0,
        pre_squash_key: NestedKey = "action_pre_squash",
        **kwargs: Any,
    ) -> None:
        super().__init__(actor_network, value_network, **kwargs)
        self._use_reach_avoid_target(gamma, margin_key, next_margin)
        self._use_saturation_penalty(saturation_penalty, pre_squash_key)

    def _reach_avoid_value_network(self) -> TensorDictModuleBase:
        return self.actor_critic

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """`DDPGLoss`'s actor loss, with the saturation penalty in its metadata."""
        return self._with_saturation_loss(super().loss_actor, tensordict)

    def trained_critic(self) -> TensorDictModuleBase:
        """The critic module passed in; DDPG trains its weights in place."""
        return self.value_network


class ReachAvoidTD3Loss(_ReachAvoidTarget, TD3Loss):
    """`TD3Loss` whose critics learn the safety value.

    TD3's twin critics, target-policy smoothing and actor on the first critic, with the target
    of [`ReachAvoidTD0Estimator`][] evaluated on the smaller of the two target critics'
    values. As in torchrl, the critics' trained weights live in the loss
    (``loss.qvalue_network_params``), not in the critic module passed in:
    [`trained_critic`][] copies the first critic's weights back into that module, which
    is then the ``Q(z, a; c)`` a
    [`LeastRestrictiveFilter`][anysafe_trl.modules.LeastRestrictiveFilter] uses.

    Args:
        actor_network: the actor ``pi(z; c)``.
        qvalue_network: the critic ``Q(z, a; c)`` (copied into ``num_qvalue_nets`` critics).
        action_spec: the action's bounded spec (for the smoothing noise's clamp).
        gamma: the initial discount (0.99 by default).
        margin_key: key of the margin.
        next_margin: see [`ReachAvoidTD0Estimator`][].
        saturation_penalty: weight of the penalty on the actor's output before ``tanh``
            (see [`ReachAvoidDDPGLoss`][]).
        pre_squash_key: where the actor writes that output.
        **kwargs: passed to `TD3Loss` (``policy_noise``,
            ``noise_clip``, ``num_qvalue_nets``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ValueOperator
        >>> actor = TensorDictModule(torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()),
        ...                          in_keys=["observation"], out_keys=["action"])
        >>> critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
        >>> loss = ReachAvoidTD3Loss(actor, critic, action_spec=Bounded(-1, 1, (1,)))
        >>> batch = TensorDict(observation=torch.randn(8, 3), action=torch.rand(8, 1),
        ...     next=TensorDict(observation=torch.randn(8, 3), margin=torch.randn(8, 1),
        ...                     done=torch.zeros(8, 1, dtype=torch.bool),
        ...                     terminated=torch.zeros(8, 1, dtype=torch.bool), batch_size=[8]),
        ...     batch_size=[8])
        >>> sorted(key for key in loss(batch).keys() if key.startswith("loss"))
        ['loss_actor', 'loss_qvalue']
        >>> loss.trained_critic() is critic
        True
    """

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        qvalue_network: TensorDictModuleBase,
        *,
        action_spec: Any,
        gamma: float = 0.99,
        margin_key: str = "margin",
        next_margin: bool = True,
        saturation_penalty: float = 0.0,
        pre_squash_key: NestedKey = "action_pre_squash",
        **kwargs: Any,
    ) -> None:
        super().__init__(actor_network, qvalue_network, action_spec=action_spec, **kwargs)
        self._critic_module = qvalue_network
        self._use_reach_avoid_target(gamma, margin_key, next_margin)
        self._use_saturation_penalty(saturation_penalty, pre_squash_key)

    def _reach_avoid_value_network(self) -> None:
        return None  # TD3 computes the next value itself and hands it to the estimator.

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """`TD3Loss`'s actor loss, with the saturation penalty in its metadata."""
        return self._with_saturation_loss(super().actor_loss, tensordict)

    @torch.no_grad()
    def trained_critic(self) -> TensorDictModuleBase:
        """The critic module passed in, holding the first trained critic's weights."""
        weights = self.qvalue_network_params.data[0]
        TensorDict.from_module(self._critic_module).data.update_(weights)
        return self._critic_module


class DiscountSchedule:
    """The discount ``g`` over training, written into a loss's value estimator.

    Two forms, as in the paper and the public code: ``warmup_steps`` at ``g = 0`` then
    ``final`` (the public code's warm-up then 0.9999), and/or an anneal from ``initial`` to
    ``final`` over ``anneal_steps`` (the paper's 0.85 to 0.9999), linear in ``log(1 - g)``.

    Args:
        loss: the loss whose ``value_estimator.gamma`` is set.
        initial: ``g`` at the start of the anneal.
        final: ``g`` after it.
        anneal_steps: steps of the anneal (0: jump straight to ``final``).
        warmup_steps: steps at ``g = 0`` before anything else.

    Examples:
        >>> from types import SimpleNamespace
        >>> import torch
        >>> loss = SimpleNamespace(value_estimator=SimpleNamespace(gamma=torch.tensor(0.0)))
        >>> schedule = DiscountSchedule(
        ...     loss, initial=0.85, final=0.9999, anneal_steps=2, warmup_steps=1)
        >>> [round(schedule.step(), 4) for _ in range(4)]
        [0.0, 0.85, 0.9961, 0.9999]
    """

    def __init__(
        self,
        loss: LossModule,
        *,
        initial: float,
        final: float,
        anneal_steps: int = 0,
        warmup_steps: int = 0,
    ) -> None:
        if not (0 <= initial < 1 and 0 <= final < 1):
            raise ValueError(
                f"DiscountSchedule: discounts must be in [0, 1), got {initial} and {final}."
            )
        if anneal_steps < 0 or warmup_steps < 0:
            raise ValueError("DiscountSchedule: step counts must be >= 0.")
        self.loss = loss
        self.initial, self.final = initial, final
        self.anneal_steps, self.warmup_steps = anneal_steps, warmup_steps
        self.steps_done = 0

    def value(self, step: int) -> float:
        """The discount at a given step."""
        if step < self.warmup_steps:
            return 0.0
        progress = step - self.warmup_steps
        if self.anneal_steps == 0 or progress >= self.anneal_steps:
            return self.final
        fraction = progress / self.anneal_steps
        log_start, log_end = (
            torch.log1p(torch.tensor(-self.initial)),
            torch.log1p(torch.tensor(-self.final)),
        )
        return float(1 - torch.exp(log_start + fraction * (log_end - log_start)))

    def step(self) -> float:
        """Set the discount of the current step in the loss and advance; returns it."""
        gamma = self.value(self.steps_done)
        self.loss.value_estimator.gamma.fill_(gamma)
        self.steps_done += 1
        return gamma
