"""Training a constraint-conditioned safety value and fallback policy by reach-avoid DDPG."""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.modules import AdditiveGaussianModule, ValueOperator
from torchrl.objectives import SoftUpdate
from tqdm.auto import tqdm

from anysafe_trl.checkpoints import (
    CheckpointError,
    load_checkpoint,
    load_state_strict,
    save_checkpoint,
)
from anysafe_trl.modules.conditioned import make_constraint_actor, make_constraint_critic
from anysafe_trl.objectives.reach_avoid import DiscountSchedule, ReachAvoidDDPGLoss
from anysafe_trl.recording import RerunRecorder

__all__ = [
    "ReachAvoidTrainingConfig",
    "SafetyNetworks",
    "check_reach_avoid_batch",
    "load_safety_networks",
    "train_reach_avoid",
]

CHECKPOINT_KIND = "reach_avoid_networks"


@dataclass(frozen=True)
class ReachAvoidTrainingConfig:
    """Networks and optimisation of reach-avoid DDPG.

    The collector gathers ``frames_per_batch`` transitions with the exploring actor, then
    ``updates_per_batch`` updates follow, until ``updates`` updates are done. The first
    ``random_frames`` transitions use uniformly random actions.

    Args:
        updates: gradient updates of actor and critic.
        batch_size: transitions per update.
        frames_per_batch: transitions collected between rounds of updates.
        updates_per_batch: updates after each collected batch.
        random_frames: transitions collected with random actions before the first update.
        buffer_size: capacity of the replay buffer.
        hidden: hidden widths of actor and critic (equal).
        constraint_embed: width of the constraint embedding.
        actor_lr: Adam learning rate of the actor.
        critic_lr: Adam learning rate of the critic.
        grad_clip: largest gradient norm of each network.
        tau: soft target-update rate.
        noise_start: std of the Gaussian exploration noise at the start.
        noise_end: its std at the end (linear anneal over the run's frames).
        gamma_initial: discount when the anneal starts.
        gamma_final: discount after the anneal.
        gamma_anneal_updates: updates of the anneal (0: ``gamma_final`` at once).
        warmup_updates: updates at ``g = 0`` before the anneal, without actor steps (the
            public code's warm-up).
        next_margin: use the next state's margin in the target (see
            :class:`ReachAvoidTD0Estimator`).
        compile: ``torch.compile`` the loss computation.
        checkpoint_every: updates between resumable checkpoints.
        log_every: updates between logged values.
        seed: seed of initialisation, noise and sampling.

    Examples:
        >>> config = ReachAvoidTrainingConfig(updates=1000, updates_per_batch=100)
        >>> config.total_frames
        12288
    """

    updates: int = 20_000
    batch_size: int = 256
    frames_per_batch: int = 1024
    updates_per_batch: int = 64
    random_frames: int = 2048
    buffer_size: int = 200_000
    hidden: tuple[int, ...] = (256, 256, 256)
    constraint_embed: int = 256
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    grad_clip: float = 10.0
    tau: float = 0.005
    noise_start: float = 0.5
    noise_end: float = 0.1
    gamma_initial: float = 0.85
    gamma_final: float = 0.9999
    gamma_anneal_updates: int = 10_000
    warmup_updates: int = 0
    next_margin: bool = True
    compile: bool = False
    checkpoint_every: int = 1000
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("updates", "batch_size", "frames_per_batch", "updates_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ReachAvoidTrainingConfig: {name} must be >= 1.")
        if self.buffer_size < self.frames_per_batch:
            raise ValueError("ReachAvoidTrainingConfig: buffer_size < frames_per_batch.")
        if not (0 <= self.gamma_initial < 1 and 0 <= self.gamma_final < 1):
            raise ValueError(
                "ReachAvoidTrainingConfig: discounts must be in [0, 1), got "
                f"{self.gamma_initial} and {self.gamma_final}."
            )

    @property
    def total_frames(self) -> int:
        """Transitions the collector gathers over the run."""
        rounds = math.ceil(self.updates / self.updates_per_batch)
        random_rounds = math.ceil(self.random_frames / self.frames_per_batch)
        return (rounds + random_rounds) * self.frames_per_batch


@dataclass
class SafetyNetworks:
    """A trained fallback policy ``pi(z; c)`` and safety critic ``Q(z, a; c)``.

    Args:
        actor: writes the fallback action.
        critic: writes ``"state_action_value"``.
        metadata: what the caller stored with them (for example the constraint variant).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
        >>> sizes = dict(hidden=(16,), constraint_embed=8)
        >>> networks = SafetyNetworks(make_constraint_actor(6, 6, 1, **sizes),
        ...                           make_constraint_critic(6, 6, 1, **sizes), {})
        >>> td = TensorDict(latent=torch.randn(4, 6), constraint=torch.randn(4, 6), batch_size=[4])
        >>> networks.value(td).shape
        torch.Size([4, 1])
    """

    actor: TensorDictModule
    critic: ValueOperator
    metadata: dict[str, Any]

    @torch.no_grad()
    def value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The safety value ``V(z; c) = Q(z, pi(z; c); c)`` of each row, shape ``[..., 1]``."""
        td = self.actor(tensordict.clone(False))
        return self.critic(td)["state_action_value"]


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
    margin_key: str = "margin",
    latent_key: str = "latent",
    constraint_key: str = "constraint",
    replay_transform: Transform | None = None,
    recording: str | os.PathLike | None = None,
    unsafe_threshold: float = 0.0,
    metadata: dict[str, Any] | None = None,
    progress: bool = True,
) -> SafetyNetworks:
    """Train ``pi(z; c)`` and ``Q(z, a; c)`` with :class:`ReachAvoidDDPGLoss` on ``env``.

    ``env`` is any TorchRL env whose observations hold the latent, the constraint
    representation and the margin, for example a
    :class:`~anysafe_trl.envs.LatentImaginationEnv` under a
    :class:`~anysafe_trl.transforms.ConstraintRelabel`. Transitions are gathered by torchrl's
    :class:`~torchrl.collectors.Collector` with Gaussian exploration noise into a replay buffer;
    targets follow a :class:`DiscountSchedule` and are soft-updated (:class:`SoftUpdate`).

    Every ``checkpoint_every`` updates the networks, targets, optimisers and counters are
    written atomically to ``output``; running again resumes from there (the replay buffer is
    refilled, not restored) and returns at once for a complete run.

    Args:
        env: the training env (batched; its action is bounded in ``[-1, 1]``).
        config: networks and optimisation.
        output: checkpoint file.
        margin_key: key of the margin.
        latent_key: key of the latent the networks read.
        constraint_key: key of the constraint representation the networks read.
        replay_transform: optional transform applied to sampled batches (for example a
            :class:`~anysafe_trl.transforms.ConstraintRelabel` that redraws constraints).
        recording: optional ``.rrd`` file of losses, mean value, fraction of sampled states
            predicted unsafe and discount.
        unsafe_threshold: value at or below which a state counts as unsafe in the recording.
        metadata: stored with the networks (returned by :func:`load_safety_networks`).
        progress: show a tqdm bar.

    Returns:
        The trained networks.

    Raises:
        KeyError: the env's transitions lack the margin, latent or constraint.
        ValueError: margins are NaN, or the constraint size changes; both are checked on every
            collected batch, before any update uses it.
    """
    output = Path(output)
    torch.manual_seed(config.seed)
    specs = env.observation_spec
    for key in (latent_key, constraint_key, margin_key):
        if key not in specs.keys():
            raise KeyError(
                f"train_reach_avoid: the env has no {key!r} observation (it has "
                f"{sorted(map(str, specs.keys()))})."
            )
    action_spec = env.action_spec
    low, high = getattr(action_spec.space, "low", None), getattr(action_spec.space, "high", None)
    if low is None or not (torch.all(low == -1) and torch.all(high == 1)):
        raise ValueError(
            "train_reach_avoid: the actor is squashed to [-1, 1], so the env's action must be "
            f"Bounded in [-1, 1]; got {action_spec}. Rescale it with torchrl's ActionScaling or "
            "a similar transform."
        )
    dims = {
        "latent_dim": specs[latent_key].shape[-1],
        "constraint_dim": specs[constraint_key].shape[-1],
        "action_dim": env.action_spec.shape[-1],
        "hidden": tuple(config.hidden),
        "constraint_embed": config.constraint_embed,
        "latent_key": latent_key,
        "constraint_key": constraint_key,
    }
    actor, critic = _build_networks(dims)
    device = env.device if env.device is not None else torch.device("cpu")
    actor, critic = actor.to(device), critic.to(device)
    loss = ReachAvoidDDPGLoss(
        actor,
        critic,
        gamma=config.gamma_initial,
        margin_key=margin_key,
        next_margin=config.next_margin,
        delay_actor=True,
        delay_value=True,
    )
    target_updater = SoftUpdate(loss, tau=config.tau)
    schedule = DiscountSchedule(
        loss,
        initial=config.gamma_initial,
        final=config.gamma_final,
        anneal_steps=config.gamma_anneal_updates,
        warmup_steps=config.warmup_updates,
    )
    actor_optimizer = torch.optim.Adam(
        loss.actor_network_params.values(True, True), config.actor_lr
    )
    critic_optimizer = torch.optim.Adam(
        loss.value_network_params.values(True, True), config.critic_lr
    )
    noise = AdditiveGaussianModule(
        env.action_spec_unbatched,
        sigma_init=config.noise_start,
        sigma_end=config.noise_end,
        annealing_num_steps=config.total_frames,
        safe=True,
        device=device,
    )
    fingerprint = {**dims, **_run_settings(config)}
    updates, frames = 0, 0
    if output.exists():
        checkpoint = load_checkpoint(output, CHECKPOINT_KIND)
        _check_same_run(checkpoint, output, fingerprint, config)
        load_state_strict(loss, checkpoint["loss"], output)
        if checkpoint["complete"]:
            return SafetyNetworks(actor.eval(), critic.eval(), dict(checkpoint["metadata"]))
        actor_optimizer.load_state_dict(checkpoint["actor_optimizer"])
        critic_optimizer.load_state_dict(checkpoint["critic_optimizer"])
        noise.load_state_dict(checkpoint["noise"])
        torch.set_rng_state(checkpoint["rng_state"])
        updates, frames = checkpoint["updates"], checkpoint["frames"]
        schedule.steps_done = updates
    compute_losses = torch.compile(loss) if config.compile else loss
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size, device=device),
        sampler=RandomSampler(),
        batch_size=config.batch_size,
        transform=replay_transform,
    )
    random_frames = config.random_frames if updates == 0 else 0
    collector = Collector(
        env,
        TensorDictSequential(actor, noise),
        frames_per_batch=config.frames_per_batch,
        total_frames=config.total_frames - frames,
        init_random_frames=random_frames,
        auto_register_policy_transforms=False,
    )
    recorder = None
    if recording is not None:
        recording = Path(recording)
        if updates:
            recording = recording.with_name(f"{recording.stem}.from-{updates}{recording.suffix}")
        recorder = RerunRecorder(recording, "anysafe_trl_reach_avoid")
    extra = {"metadata": metadata or {}, "dims": dims, "fingerprint": fingerprint}
    networks = SafetyNetworks(actor, critic, extra["metadata"])
    bar = tqdm(total=config.updates, initial=updates, desc="reach-avoid", disable=not progress)
    in_keys = [*actor.in_keys, *critic.in_keys]
    try:
        for batch in collector:
            check_reach_avoid_batch(
                batch,
                margin_key=margin_key,
                in_keys=in_keys,
                constraint_key=constraint_key,
                constraint_dim=dims["constraint_dim"],
            )
            buffer.extend(batch.reshape(-1))
            frames += batch.batch_size.numel()
            noise.step(batch.batch_size.numel())
            if len(buffer) < config.random_frames or updates >= config.updates:
                continue
            for _ in range(min(config.updates_per_batch, config.updates - updates)):
                gamma = schedule.step()
                warming_up = updates < config.warmup_updates
                sample = buffer.sample()
                losses = compute_losses(sample)
                critic_optimizer.zero_grad(set_to_none=True)
                actor_optimizer.zero_grad(set_to_none=True)
                (losses["loss_value"] + losses["loss_actor"]).backward()
                torch.nn.utils.clip_grad_norm_(
                    critic_optimizer.param_groups[0]["params"], config.grad_clip
                )
                critic_optimizer.step()
                if not warming_up:
                    torch.nn.utils.clip_grad_norm_(
                        actor_optimizer.param_groups[0]["params"], config.grad_clip
                    )
                    actor_optimizer.step()
                target_updater.step()
                updates += 1
                bar.update()
                if updates % config.log_every == 0 or updates == config.updates:
                    values = _log_values(networks, sample, losses, gamma, unsafe_threshold)
                    bar.set_postfix(value=f"{values['value_mean']:.3f}", gamma=f"{gamma:.4f}")
                    if recorder is not None:
                        recorder.scalars(
                            updates, {f"reach_avoid/{k}": v for k, v in values.items()}
                        )
                if updates % config.checkpoint_every == 0 or updates == config.updates:
                    _save(
                        output,
                        loss,
                        actor_optimizer,
                        critic_optimizer,
                        noise,
                        updates,
                        frames,
                        config,
                        extra,
                    )
            if updates >= config.updates:
                break
    finally:
        collector.shutdown()
        bar.close()
        if recorder is not None:
            recorder.close()
    actor.eval()
    critic.eval()
    return networks


def load_safety_networks(
    path: str | os.PathLike, device: torch.device | str | None = None
) -> SafetyNetworks:
    """Load the networks of a completed :func:`train_reach_avoid` run.

    Args:
        path: the checkpoint file.
        device: device of the returned networks (CPU by default).

    Raises:
        CheckpointError: the file is missing, truncated, of another kind, incomplete, or its
            weights do not fit the networks it describes.
    """
    checkpoint = load_checkpoint(path, CHECKPOINT_KIND)
    if not checkpoint["complete"]:
        raise CheckpointError(
            f"{path} is a partial run ({checkpoint['updates']} updates); finish training first."
        )
    actor, critic = _build_networks(checkpoint["dims"])
    load_state_strict(actor, checkpoint["actor"], path)
    load_state_strict(critic, checkpoint["critic"], path)
    return SafetyNetworks(
        actor.to(device).eval(), critic.to(device).eval(), dict(checkpoint["metadata"])
    )


def _build_networks(dims: dict[str, Any]) -> tuple[TensorDictModule, ValueOperator]:
    shared = {
        "hidden": tuple(dims["hidden"]),
        "constraint_embed": dims["constraint_embed"],
        "latent_key": dims["latent_key"],
        "constraint_key": dims["constraint_key"],
    }
    sizes = (dims["latent_dim"], dims["constraint_dim"], dims["action_dim"])
    return make_constraint_actor(*sizes, **shared), make_constraint_critic(*sizes, **shared)


@torch.no_grad()
def _log_values(
    networks: SafetyNetworks,
    sample: TensorDictBase,
    losses: TensorDictBase,
    gamma: float,
    unsafe_threshold: float,
) -> dict[str, float]:
    values = networks.value(sample)
    return {
        "loss_value": losses["loss_value"].item(),
        "loss_actor": losses["loss_actor"].item(),
        "value_mean": values.mean().item(),
        "unsafe_fraction": (values <= unsafe_threshold).float().mean().item(),
        "gamma": gamma,
    }


# Settings that do not change the weights a run produces up to a given update.
_BOOKKEEPING = {"updates", "checkpoint_every", "log_every", "compile"}


def _run_settings(config: ReachAvoidTrainingConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(config).items() if k not in _BOOKKEEPING}


def _check_same_run(checkpoint, output, fingerprint, config) -> None:
    saved = checkpoint["fingerprint"]
    if saved != fingerprint:
        changed = sorted(key for key in fingerprint if saved.get(key) != fingerprint[key])
        raise CheckpointError(
            f"Checkpoint {output} was made with other networks or settings (differs in "
            f"{changed}); delete it or write to another file."
        )
    if checkpoint["updates"] > config.updates:
        raise CheckpointError(
            f"Checkpoint {output} has {checkpoint['updates']} updates, past the "
            f"{config.updates} asked for."
        )


def _save(
    output, loss, actor_optimizer, critic_optimizer, noise, updates, frames, config, extra
) -> None:
    save_checkpoint(
        output,
        CHECKPOINT_KIND,
        {
            "loss": loss.state_dict(),
            "actor": loss.actor_network.state_dict(),
            "critic": loss.value_network.state_dict(),
            "actor_optimizer": actor_optimizer.state_dict(),
            "critic_optimizer": critic_optimizer.state_dict(),
            "noise": noise.state_dict(),
            "rng_state": torch.get_rng_state(),
            "updates": updates,
            "frames": frames,
            "complete": updates == config.updates,
            **extra,
        },
    )
