"""Configuration every recipe shares: how it runs, its world model, its filter stage."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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

    Examples:
        >>> RunOptions().progress
        True
    """

    run_dir: Path = Path("runs/recipe")
    redo: bool = False
    device: str | None = None
    threads: int | None = None
    progress: bool = True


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
