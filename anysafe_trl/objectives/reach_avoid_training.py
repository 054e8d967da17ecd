"""Training a constraint-conditioned safety value and fallback policy by reach-avoid DDPG."""

from __future__ import annotations

import os
import warnings
from dataclasses import asdict
from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import LossModule, SoftUpdate
from torchrl.record.loggers import Logger

from anysafe_trl.objectives.exact_resume import _CollectionState, _TrainedCritic
from anysafe_trl.objectives.reach_avoid import (
    DiscountSchedule,
    ReachAvoidDDPGLoss,
    ReachAvoidTD3Loss,
)
from anysafe_trl.objectives.reach_avoid_config import ReachAvoidTrainingConfig
from anysafe_trl.objectives.safety_networks import (
    CHECKPOINT_KIND,
    SafetyNetworks,
    _build_networks,
    _structure,
)
from anysafe_trl.resumable_training import (
    ResumableTraining,
    state_fingerprint,
)

__all__ = ["check_reach_avoid_batch", "train_reach_avoid"]


def check_reach_avoid_batch(
    batch: TensorDictBase,
    *,
    margin_key: str,
    in_keys: list,
    constraint_key: str = "constraint",
    constraint_dim: int | None = None,
) -> None:
    """Raise a clear error unless ``batch`` can train a reach-avoid loss.

    Args:
        batch: collected transitions.
        margin_key: key of the margin (read at the root and under ``"next"``).
        in_keys: keys the networks read.
        constraint_key: key of the constraint representation.
        constraint_dim: expected size of the constraint representation (if given).

    Raises:
        KeyError: a margin or network input is missing.
        ValueError: a margin is NaN or inf, or has the wrong shape, or the constraint size differs.
    """
    for key in (("next", margin_key), *in_keys):
        if batch.get(key, None) is None:
            raise KeyError(
                f"Reach-avoid training needs {key!r} in each transition; the batch has "
                f"{sorted(map(str, batch.keys(True, True)))}. Add the transform that writes it "
                "(for example ConstraintRelabel)."
            )
    margin = batch.get(("next", margin_key))
    if margin.shape[-1] != 1:
        raise ValueError(f"Margins must have a trailing size 1, got {tuple(margin.shape)}.")
    if not torch.isfinite(margin).all():
        raise ValueError(f"Margins {margin_key!r} contain NaN or inf.")
    if constraint_dim is not None:
        size = batch.get(constraint_key).shape[-1]
        if size != constraint_dim:
            raise ValueError(
                f"Constraints have {size} entries but the networks expect {constraint_dim}."
            )


def train_reach_avoid(
    env: EnvBase,
    config: ReachAvoidTrainingConfig,
    output: str | os.PathLike,
    *,
    actor: TensorDictModuleBase | None = None,
    critic: TensorDictModuleBase | None = None,
    margin_key: str = "margin",
    latent_key: str = "latent",
    constraint_key: str = "constraint",
    replay_transform: Transform | None = None,
    logger: Logger | None = None,
    unsafe_threshold: float = 0.0,
    metadata: dict[str, Any] | None = None,
    progress: bool = True,
) -> SafetyNetworks:
    """Train ``pi(z; c)`` and ``Q(z, a; c)`` by reach-avoid DDPG or TD3 on ``env``.

    ``env`` is any TorchRL env whose observations hold the latent, the constraint
    representation and the margin, for example a
    [`LatentImaginationEnv`][anysafe_trl.envs.LatentImaginationEnv] under a
    [`ConstraintRelabel`][anysafe_trl.transforms.ConstraintRelabel]. Transitions are gathered by
    torchrl's `Collector` with Gaussian exploration noise into a replay buffer; the loss is
    [`ReachAvoidDDPGLoss`][] or [`ReachAvoidTD3Loss`][] (``config.algorithm``), its discount follows
    a [`DiscountSchedule`][] and its targets are soft-updated (`SoftUpdate`).

    The networks are built from ``config.hidden`` and ``config.constraint_embed``
    ([`make_constraint_actor`][anysafe_trl.modules.make_constraint_actor] and
    [`make_constraint_critic`][anysafe_trl.modules.make_constraint_critic]) unless ``actor`` and
    ``critic`` are given: any TensorDict modules, the actor writing ``"action"`` inside the env's
    bounds, the critic ``"state_action_value"`` from the action. The networks that come back are the
    trained ones (for TD3 the critic holds the first twin's weights), ready for a
    [`LeastRestrictiveFilter`][anysafe_trl.modules.LeastRestrictiveFilter].

    Training is resumable
    ([`ResumableTraining`][anysafe_trl.resumable_training.ResumableTraining]): every
    ``checkpoint_every`` updates the networks, targets, optimisers, noise and random state
    are written atomically to ``output``; running again resumes from there (the replay buffer
    is refilled, not restored, unless ``config.exact_resume``) and returns at once for a
    complete run. The checkpoint is tied
    to what defines the run: the settings, the networks' structure, and the parameters and
    buffers of ``env`` and ``replay_transform`` (the margin module, the constraint bank, the
    world model, the start latents). A changed one is refused, never silently reused.

    Args:
        env: the training env (batched; its action is bounded, in ``[-1, 1]`` for the built-in
            actor).
        config: networks and optimisation.
        output: checkpoint file.
        actor: an optional fallback policy of your own (with ``critic``).
        critic: an optional safety critic of your own (with ``actor``).
        margin_key: key of the margin.
        latent_key: key of the latent the built-in networks read.
        constraint_key: key of the constraint representation the built-in networks read.
        replay_transform: optional transform applied to sampled batches (for example a
            [`ConstraintRelabel`][anysafe_trl.transforms.ConstraintRelabel] that redraws
            constraints); its output is checked on every sample.
        logger: any torchrl logger for the losses, the mean value, the fraction of sampled
            states predicted unsafe and the discount.
        unsafe_threshold: value at or below which a state counts as unsafe in the log.
        metadata: stored with the networks (returned by [`load_safety_networks`][]).
        progress: show a tqdm bar.

    Returns:
        The trained networks.

    Raises:
        KeyError: the env's transitions lack the margin, latent, constraint or an input of
            the given networks.
        ValueError: only one of ``actor`` and ``critic`` is given, the action is not bounded
            (or not in ``[-1, 1]`` for the built-in actor), margins are NaN, or the constraint
            size changes; the last two are checked on every collected and every sampled
            batch, before any update uses it.
        CheckpointError: ``output`` holds another run or a broken file.
    """
    specs = env.observation_spec
    for key in (latent_key, constraint_key, margin_key):
        if key not in specs.keys():
            raise KeyError(
                f"train_reach_avoid: the env has no {key!r} observation (it has "
                f"{sorted(map(str, specs.keys()))})."
            )
    if (actor is None) != (critic is None):
        raise ValueError("train_reach_avoid: give both actor and critic, or neither.")
    user_networks = actor is not None
    _check_action_spec(env.action_spec, unit_box=not user_networks)
    dims = {
        "latent_dim": specs[latent_key].shape[-1],
        "constraint_dim": specs[constraint_key].shape[-1],
        "action_dim": env.action_spec.shape[-1],
        "hidden": tuple(config.hidden),
        "constraint_embed": config.constraint_embed,
        "latent_key": latent_key,
        "constraint_key": constraint_key,
    }
    run = ResumableTraining(
        output,
        CHECKPOINT_KIND,
        total_steps=config.updates,
        seed=config.seed,
        fingerprint={},
        checkpoint_every=config.checkpoint_every,
        log_every=config.log_every,
        logger=logger,
        description=f"reach-avoid {config.algorithm}",
        progress=progress,
    )
    if user_networks:
        _check_network_inputs(actor, critic, specs)
    else:
        actor, critic = _build_networks(dims)
    device = env.device if env.device is not None else torch.device("cpu")
    actor, critic = actor.to(device), critic.to(device)
    run.fingerprint = {  # known once the networks exist, which the seeding precedes
        "settings": _run_settings(config),
        "networks": {"actor": _structure(actor), "critic": _structure(critic)},
        "dims": None if user_networks else dims,
        "margin_key": margin_key,
        "inputs": state_fingerprint(env, replay_transform),
    }
    run.fingerprint_defaults = {"settings": _run_settings(ReachAvoidTrainingConfig())}
    run.static = {"metadata": metadata or {}, "dims": None if user_networks else dims}
    loss = _make_loss(actor, critic, config, margin_key, env.action_spec_unbatched)
    target_updater = SoftUpdate(loss, tau=config.tau)
    schedule = DiscountSchedule(
        loss,
        initial=config.gamma_initial,
        final=config.gamma_final,
        anneal_steps=config.gamma_anneal_updates,
        warmup_steps=config.warmup_updates,
    )
    critic_params = (
        loss.qvalue_network_params if config.algorithm == "td3" else (loss.value_network_params)
    )
    actor_optimizer = torch.optim.Adam(
        loss.actor_network_params.values(True, True), config.actor_lr, fused=True
    )
    critic_optimizer = torch.optim.Adam(
        critic_params.values(True, True), config.critic_lr, fused=True
    )
    noise = AdditiveGaussianModule(
        env.action_spec_unbatched,
        sigma_init=config.noise_start,
        sigma_end=config.noise_end,
        annealing_num_steps=config.total_frames,
        safe=True,
        device=device,
    )
    collection = _CollectionState(env, exact=config.exact_resume)
    checkpoint = run.resume(
        loss=loss,
        actor_optimizer=actor_optimizer,
        critic_optimizer=critic_optimizer,
        noise=noise,
        actor=actor,
        critic=_TrainedCritic(loss),
        collection=collection,
    )
    networks = SafetyNetworks(
        actor, loss.trained_critic(), checkpoint.get("metadata", run.static["metadata"])
    )
    if run.complete:
        return networks.eval()
    frames = checkpoint.get("frames", 0)
    schedule.steps_done = run.step
    compute_losses = _CompiledOrEager(loss) if config.compile else loss
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size, device=device),
        sampler=RandomSampler(),
        batch_size=config.batch_size,
        transform=replay_transform,
    )
    collector = Collector(
        env,
        TensorDictSequential(actor, noise),
        frames_per_batch=config.frames_per_batch,
        total_frames=config.total_frames - frames,
        init_random_frames=config.random_frames if run.step == 0 else 0,
        auto_register_policy_transforms=False,
    )
    collection.attach(buffer, collector)
    check = partial(
        check_reach_avoid_batch,
        margin_key=margin_key,
        in_keys=[*actor.in_keys, *critic.in_keys],
        constraint_key=constraint_key,
        constraint_dim=dims["constraint_dim"],
    )
    value_loss = "loss_qvalue" if config.algorithm == "td3" else "loss_value"
    try:
        with run:
            for batch in collector:
                check(batch)
                buffer.extend(batch.reshape(-1))
                frames += batch.batch_size.numel()
                noise.step(batch.batch_size.numel())
                if len(buffer) < config.random_frames or run.complete:
                    continue
                for _ in range(min(config.updates_per_batch, config.updates - run.step)):
                    gamma = schedule.step()
                    sample = buffer.sample()
                    if replay_transform is not None:
                        check(sample)
                    losses = compute_losses(sample)
                    critic_optimizer.zero_grad(set_to_none=True)
                    actor_optimizer.zero_grad(set_to_none=True)
                    sum(
                        value for key, value in losses.items() if key.startswith("loss_")
                    ).backward()
                    torch.nn.utils.clip_grad_norm_(
                        critic_optimizer.param_groups[0]["params"], config.grad_clip, foreach=True
                    )
                    critic_optimizer.step()
                    if _actor_step_due(config, run.step):
                        torch.nn.utils.clip_grad_norm_(
                            actor_optimizer.param_groups[0]["params"],
                            config.grad_clip,
                            foreach=True,
                        )
                        actor_optimizer.step()
                    target_updater.step()
                    run.advance(frames=frames)
                    if run.log_due:
                        loss.trained_critic()
                        values = _log_values(
                            networks,
                            sample,
                            losses[value_loss],
                            losses["loss_actor"],
                            unsafe_threshold,
                        )
                        run.log(
                            {**values, "reach_avoid/gamma": gamma},
                            value=f"{values['reach_avoid/value_mean']:.3f}",
                            gamma=f"{gamma:.4f}",
                        )
                if run.complete:
                    break
    finally:
        collector.shutdown()
    loss.trained_critic()
    return networks.eval()


class _CompiledOrEager:
    """``torch.compile(loss)``, or ``loss`` itself with a one-line warning where compiling fails.

    Compilation happens on the first batch; if it raises (no C compiler, an operator inductor
    cannot lower, ...), that batch and every later one run eagerly.
    """

    def __init__(self, loss: LossModule) -> None:
        self.loss, self.compute, self.first = loss, torch.compile(loss), True

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if not self.first:
            return self.compute(batch)
        self.first = False
        try:
            return self.compute(batch)
        except Exception as error:  # torch.compile fails in many ways; eager needs none of them
            reason = (str(error).strip().splitlines() or [""])[0][:200]
            warnings.warn(
                f"torch.compile of {type(self.loss).__name__} failed "
                f"({type(error).__name__}: {reason}); training runs the loss eagerly.",
                RuntimeWarning,
                stacklevel=2,
            )
            self.compute = self.loss
            return self.loss(batch)


def _check_action_spec(action_spec, *, unit_box: bool) -> None:
    low, high = getattr(action_spec.space, "low", None), getattr(action_spec.space, "high", None)
    if low is None:
        raise ValueError(
            f"train_reach_avoid: the env's action must be Bounded (the exploration noise and "
            f"TD3's smoothing are clamped to it); got {action_spec}."
        )
    if unit_box and not (torch.all(low == -1) and torch.all(high == 1)):
        raise ValueError(
            "train_reach_avoid: the built-in actor is squashed to [-1, 1], so the env's action "
            f"must be Bounded in [-1, 1]; got {action_spec}. Rescale it with torchrl's "
            "ActionScaling or a similar transform, or pass an actor of your own."
        )


def _check_network_inputs(actor, critic, specs) -> None:
    if "action" not in actor.out_keys:
        raise ValueError(
            f"train_reach_avoid: the actor must write 'action', it writes {actor.out_keys}."
        )
    if "state_action_value" not in critic.out_keys:
        raise ValueError(
            "train_reach_avoid: the critic must write 'state_action_value', it writes "
            f"{critic.out_keys}."
        )
    available = set(specs.keys(True, True)) | {"action"}
    missing = [key for key in (*actor.in_keys, *critic.in_keys) if key not in available]
    if missing:
        raise KeyError(
            f"train_reach_avoid: the networks read {missing}, which the env does not observe "
            f"(it has {sorted(map(str, specs.keys(True, True)))})."
        )


def _make_loss(actor, critic, config, margin_key, action_spec) -> LossModule:
    shared = {
        "gamma": config.gamma_initial,
        "margin_key": margin_key,
        "next_margin": config.next_margin,
        "delay_actor": True,
        "loss_function": "l2",
        "saturation_penalty": config.saturation_penalty,
    }
    if config.algorithm == "td3":
        return ReachAvoidTD3Loss(
            actor,
            critic,
            action_spec=action_spec,
            policy_noise=config.td3_policy_noise,
            noise_clip=config.td3_noise_clip,
            delay_qvalue=True,
            **shared,
        )
    return ReachAvoidDDPGLoss(actor, critic, delay_value=True, **shared)


def _actor_step_due(config: ReachAvoidTrainingConfig, update_index: int) -> bool:
    """Whether update ``update_index`` (0-based) also steps the actor."""
    if update_index < config.warmup_updates:
        return False
    return config.algorithm != "td3" or (update_index + 1) % config.td3_policy_delay == 0


@torch.no_grad()
def _log_values(
    networks: SafetyNetworks,
    sample: TensorDictBase,
    loss_value: torch.Tensor,
    loss_actor: torch.Tensor,
    unsafe_threshold: float,
) -> dict[str, float]:
    values = networks.value(sample)
    return {
        "reach_avoid/loss_value": loss_value.item(),
        "reach_avoid/loss_actor": loss_actor.item(),
        "reach_avoid/value_mean": values.mean().item(),
        "reach_avoid/unsafe_fraction": (values <= unsafe_threshold).float().mean().item(),
    }


# Settings that do not change the weights a run produces up to a given update.
_BOOKKEEPING = {"updates", "checkpoint_every", "log_every", "compile", "exact_resume"}


def _run_settings(config: ReachAvoidTrainingConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(config).items() if k not in _BOOKKEEPING}
