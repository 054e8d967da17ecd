"""The settings of reach-avoid training: networks, optimisation, discount and collection."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ReachAvoidTrainingConfig"]


ALGORITHMS = ("ddpg", "td3")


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
            [`ReachAvoidTD0Estimator`][]).
        algorithm: ``"ddpg"`` ([`ReachAvoidDDPGLoss`][], the paper's) or ``"td3"``
            ([`ReachAvoidTD3Loss`][]: twin critics, target smoothing, delayed actor).
        td3_policy_noise: std of TD3's target-action smoothing noise (action units).
        td3_noise_clip: TD3's clip of that noise.
        td3_policy_delay: TD3's critic updates per actor update.
        saturation_penalty: weight of the actor's mean squared output before ``tanh`` (the
            losses' ``saturation_penalty``): it keeps the actor from settling on one constant
            full action where ``tanh`` has no gradient left.
        compile: ``torch.compile`` the loss computation; where compiling fails, a warning
            says why and the loss runs eagerly.
        exact_resume: checkpoints also hold the replay buffer, the collector's current
            transition and the env's random generators, so that a resumed run continues
            exactly as if it had never stopped. Checkpoints then fall between collected
            batches (``checkpoint_every`` must be a multiple of ``updates_per_batch``) and
            grow with the buffer; without it a resumed run refills the buffer and its weights
            drift from an uninterrupted run's.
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
    algorithm: str = "ddpg"
    td3_policy_noise: float = 0.2
    td3_noise_clip: float = 0.5
    td3_policy_delay: int = 2
    saturation_penalty: float = 0.0
    compile: bool = False
    exact_resume: bool = False
    checkpoint_every: int = 1000
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("updates", "batch_size", "frames_per_batch", "updates_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ReachAvoidTrainingConfig: {name} must be >= 1.")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(
                f"ReachAvoidTrainingConfig: algorithm must be one of {ALGORITHMS}, got "
                f"{self.algorithm!r}."
            )
        if self.exact_resume and self.checkpoint_every % self.updates_per_batch:
            raise ValueError(
                "ReachAvoidTrainingConfig: exact_resume needs checkpoint_every to be a multiple "
                f"of updates_per_batch (got {self.checkpoint_every} and "
                f"{self.updates_per_batch}), so that checkpoints fall between batches."
            )
        if self.td3_policy_delay < 1:
            raise ValueError("ReachAvoidTrainingConfig: td3_policy_delay must be >= 1.")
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
