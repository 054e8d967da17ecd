"""Training of the RSSM world model on windows of an offline dataset, resumable."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import torch
from torchrl.record.loggers import Logger

from anysafe_trl._checks import require_counts, require_positive
from anysafe_trl.checkpoints import load_state_strict
from anysafe_trl.recording import RerunLogger
from anysafe_trl.resumable_training import ResumableTraining, load_finished_checkpoint
from anysafe_trl.world_models.loss import RSSMWorldModelLoss
from anysafe_trl.world_models.rssm import RSSMWorldModel
from anysafe_trl.world_models.rssm_config import RSSMConfig

if TYPE_CHECKING:
    from anysafe_trl.data import OfflineDataset

__all__ = ["WorldModelTrainingConfig", "load_world_model", "train_world_model"]

CHECKPOINT_KIND = "rssm_world_model"


@dataclass(frozen=True)
class WorldModelTrainingConfig:
    """Optimisation of the world model.

    Examples:
        >>> WorldModelTrainingConfig(steps=10_000, slice_len=64, lr=1e-4).batch_size
        16

    Args:
        steps: gradient steps.
        batch_size: windows per step.
        slice_len: rows per window.
        lr: Adam learning rate.
        grad_clip: largest gradient norm.
        free_nats: see [`RSSMWorldModelLoss`][].
        kl_balance: see [`RSSMWorldModelLoss`][].
        kl_scale: see [`RSSMWorldModelLoss`][].
        foreground_weight: see [`RSSMWorldModelLoss`][].
        auxiliary_key: see [`RSSMWorldModelLoss`][].
        auxiliary_weight: see [`RSSMWorldModelLoss`][].
        checkpoint_every: steps between resumable checkpoints.
        log_every: steps between logged losses.
        image_every: steps between logged reconstructions.
        seed: seed of window sampling and initialisation.
    """

    steps: int = 1000
    batch_size: int = 16
    slice_len: int = 32
    lr: float = 6e-4
    grad_clip: float = 100.0
    free_nats: float = 1.0
    kl_balance: float = 0.8
    kl_scale: float = 1.0
    foreground_weight: float = 0.0
    auxiliary_key: str | None = None
    auxiliary_weight: float = 1.0
    checkpoint_every: int = 100
    log_every: int = 10
    image_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        require_counts(
            self, "steps", "batch_size", "slice_len", "checkpoint_every", "log_every", "image_every"
        )
        require_positive(self, "lr", "grad_clip")


def train_world_model(
    dataset: OfflineDataset,
    model_config: RSSMConfig,
    training: WorldModelTrainingConfig,
    output: str | os.PathLike,
    *,
    split: str = "train",
    logger: Logger | None = None,
    device: torch.device | str | None = None,
    progress: bool = True,
) -> RSSMWorldModel:
    """Train a world model, resuming from ``output``'s partial checkpoint if there is one.

    Every ``checkpoint_every`` steps the model, the optimiser, the step and the random state
    are written atomically to ``output`` with ``"complete": False``; after the last step the
    file is rewritten with ``"complete": True``. Running again with the same arguments picks
    up where an interrupted run stopped, and returns at once for a complete one.

    Args:
        dataset: offline dataset with ``"pixels"``, ``"proprio"``, ``"prev_action"``,
            ``"is_init"`` and ``"episode"``.
        model_config: sizes of the model.
        training: optimisation settings.
        output: checkpoint file.
        split: the dataset split to train on.
        logger: any torchrl logger for the losses; a
            [`RerunLogger`][anysafe_trl.recording.RerunLogger] also gets reconstructions every
            ``image_every`` steps.
        device: device of the model and of the sampled windows (CPU by default).
        progress: show a tqdm bar.

    Returns:
        The trained model, in eval mode.
    """
    run = ResumableTraining(
        output,
        CHECKPOINT_KIND,
        total_steps=training.steps,
        seed=training.seed,
        fingerprint=_fingerprint(model_config, training, dataset.fingerprint),
        fingerprint_defaults=_fingerprint(RSSMConfig(), WorldModelTrainingConfig()),
        static={"model_config": asdict(model_config), "training": asdict(training)},
        checkpoint_every=training.checkpoint_every,
        log_every=training.log_every,
        logger=logger,
        description="world model",
        progress=progress,
    )
    model = RSSMWorldModel(model_config).to(device)
    loss_module = RSSMWorldModelLoss(
        model,
        free_nats=training.free_nats,
        kl_balance=training.kl_balance,
        kl_scale=training.kl_scale,
        foreground_weight=training.foreground_weight,
        auxiliary_key=training.auxiliary_key,
        auxiliary_weight=training.auxiliary_weight,
    )
    if training.auxiliary_key is not None:
        model.set_auxiliary_statistics(dataset[split][training.auxiliary_key])
    optimizer = torch.optim.Adam(model.parameters(), lr=training.lr, fused=True)
    run.resume(model=model, optimizer=optimizer)
    if run.complete:
        return model.eval()
    buffer = dataset.replay_buffer(
        split, batch_size=training.batch_size, slice_len=training.slice_len, device=device
    )
    model.train()
    with run:
        while not run.complete:
            window = buffer.sample()
            losses = loss_module(window)
            total = sum(value for key, value in losses.items() if key.startswith("loss_"))
            if not torch.isfinite(total):
                raise FloatingPointError(
                    f"World-model loss became {total.item()} at step {run.step}."
                )
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), training.grad_clip)
            optimizer.step()
            step = run.advance()
            if run.log_due:
                values = {f"world_model/{key}": value.item() for key, value in losses.items()}
                values["world_model/grad_norm"] = grad_norm.item()
                run.log(
                    values,
                    pixels=f"{values['world_model/loss_pixels']:.1f}",
                    kl=f"{values['world_model/kl']:.2f}",
                )
            if isinstance(logger, RerunLogger) and (
                step % training.image_every == 0 or step == training.steps
            ):
                _log_reconstructions(logger, step, model, window)
    return model.eval()


def load_world_model(
    path: str | os.PathLike, device: torch.device | str | None = None
) -> RSSMWorldModel:
    """Load a completely trained world model from a checkpoint of [`train_world_model`][].

    Args:
        path: the checkpoint file.
        device: device of the returned model (CPU by default).

    Returns:
        The model, in eval mode.

    Raises:
        CheckpointError: the file is missing, truncated, of another kind, incomplete, or its
            weights do not fit the model its configuration describes.
    """
    checkpoint = load_finished_checkpoint(path, CHECKPOINT_KIND)
    model = RSSMWorldModel(RSSMConfig(**checkpoint["model_config"]))
    load_state_strict(model, checkpoint["state"]["model"], path)
    return model.to(device).eval()


def _fingerprint(model_config, training, dataset_fingerprint=None) -> dict:
    """What defines a world-model run: the model, the optimisation and (if given) the data."""
    settings = {k: v for k, v in asdict(training).items() if k not in _BOOKKEEPING}
    fingerprint = {"model_config": asdict(model_config), "training": settings}
    if dataset_fingerprint is not None:
        fingerprint["dataset"] = dataset_fingerprint
    return fingerprint


# Settings that do not change the weights a run produces up to a given step.
_BOOKKEEPING = {"steps", "checkpoint_every", "log_every", "image_every"}


@torch.no_grad()
def _log_reconstructions(logger: RerunLogger, step: int, model: RSSMWorldModel, window) -> None:
    model.eval()
    sample = window[:4, -1:]
    latents = model.observe(window[:4], sample=False)[:, -1:]
    reconstruction = model.decode(latents)["reco_pixels"][:, 0]
    target = model.image_targets(sample["pixels"])[:, 0]
    logger.log_image("world_model/targets", _to_uint8(target), step)
    logger.log_image("world_model/reconstructions", _to_uint8(reconstruction), step)
    model.train()


def _to_uint8(images: torch.Tensor) -> torch.Tensor:
    return ((images + 0.5).clamp(0, 1) * 255).round().to(torch.uint8)
