"""Configuration every recipe shares: how it runs, its world model, its filter stage."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from anysafe_trl._checks import require_counts
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig


@dataclass(frozen=True)
class RunOptions:
    """How a recipe runs, beside what it makes; changing one remakes nothing.

    Args:
        run_dir: folder holding every stage's artefact; a stage whose artefact is current is
            skipped unless ``redo`` is set.
        redo: recompute the selected stages even when their artefacts are current.
        device: device for training (``"cpu"``, ``"cuda"``); ``None`` picks CUDA when
            available.
        threads: torch's intra-op threads; ``None`` measures, when the run starts, the usable
            cores that other processes leave free
            ([`choose_threads`][anysafe_trl.threads.choose_threads]). The thread count changes
            the last bits of every number, so pin it to rerun a result bit for bit.
        progress: show progress bars.

    Raises:
        ValueError: ``threads`` is below 1, or ``device`` is not a torch device or is a CUDA
            device where torch finds none; the command line reports it before any work.

    Examples:
        >>> RunOptions().progress
        True
        >>> RunOptions(threads=0)
        Traceback (most recent call last):
        ...
        ValueError: threads must be None (measure) or at least 1, got 0.
    """

    run_dir: Path = Path("runs/recipe")
    redo: bool = False
    device: str | None = None
    threads: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be None (measure) or at least 1, got {self.threads}.")
        if self.device is None:
            return
        try:
            device = torch.device(self.device)
        except RuntimeError as err:
            raise ValueError(f"device {self.device!r} is not a torch device: {err}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(
                f"device {self.device!r} was asked for, but torch finds no CUDA device here; "
                "leave the device out to use CUDA only where there is one."
            )


@dataclass(frozen=True)
class WorldModelStage:
    """The world model's sizes and its training (the task sets the sizes its env fixes).

    Args:
        model: sizes of the RSSM.
        training: its optimisation.

    Examples:
        >>> WorldModelStage().training.steps
        1000
    """

    model: RSSMConfig = RSSMConfig()
    training: WorldModelTrainingConfig = WorldModelTrainingConfig()


@dataclass(frozen=True)
class FilterStage:
    """The settings of the shared filter stage: training in imagination.

    Args:
        training: networks and reach-avoid settings.
        imagined_envs: imagined rollouts stepped as one batch.
        horizon: imagination horizon.
        single_image_starts: start latents encoded from single training images, added to the
            posterior latents of the training episodes.
        constraint_bank: constraint images drawn from the training split.
        workers: filters trained at once, each in its own process with one torch thread; a
            bookkeeping setting, so changing it retrains nothing.

    Examples:
        >>> FilterStage().workers
        1
    """

    training: ReachAvoidTrainingConfig = ReachAvoidTrainingConfig()
    imagined_envs: int = 256
    horizon: int = 16
    single_image_starts: int = 4096
    constraint_bank: int = 1024
    workers: int = 1

    def __post_init__(self) -> None:
        require_counts(self, "imagined_envs", "horizon", "constraint_bank", "workers")
