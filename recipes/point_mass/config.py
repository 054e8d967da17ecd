"""The point-mass recipe's configuration and presets."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, get_args

from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.pipeline import FilterStage, RunOptions, WorldModelStage
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal["collect", "world_model", "projector", "calibrate", "filter", "evaluate", "report"]


@dataclass(frozen=True)
class PointMassRecipeConfig(RunOptions):
    """Avoid the disk of radius ``eps`` around the dot shown in a constraint image.

    Args:
        run_dir: folder holding every stage's artefact.
        episodes: episodes of the train, calibration and test splits.
        steps: steps per episode.
        eps: failure radius. The point mass can always stop, so the safe set is exactly the
            states at least ``eps`` from the constraint's dot.
        label_bandwidth: the projector's label is the Gaussian kernel of the two positions'
            distance with this bandwidth (a kernel, so cosines can fit it).
        alpha: calibration miscoverage.
        pairs: calibration pairs (disjoint, one image per episode).
        grid: side of the evaluation grid of positions, and constraints (test images).
        world_model: the world model (its image size is 32, its action size 2).
        projector: the projector's training.
        filter: the filter stage. Its target reads each state's own margin
            (``next_margin=False``): the point mass moves 0.1 a step, so from within 0.1 of the
            disk's edge it leaves in one step, and a value of the next margins alone calls those
            states safe.
        stages: stages to run, in pipeline order.

    Examples:
        >>> PointMassRecipeConfig(eps=0.2).eps
        0.2
    """

    run_dir: Path = Path("runs/point-mass-quick")
    episodes: tuple[int, int, int] = (400, 400, 40)
    steps: int = 30
    eps: float = 0.3
    label_bandwidth: float = 0.2
    alpha: float = 0.05
    pairs: int = 150
    grid: tuple[int, int] = (21, 20)
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(32, stoch_dim=16, deter_dim=128, hidden_dim=128, channels=16, grayscale=True),
        WorldModelTrainingConfig(steps=1500, slice_len=24),
    )
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(steps=2000, hidden=(128,))
    filter: FilterStage = FilterStage(
        ReachAvoidTrainingConfig(
            updates=8000, hidden=(128, 128), gamma_anneal_updates=4000, next_margin=False
        ),
        horizon=8,
    )
    stages: tuple[Stage, ...] = get_args(Stage)


PRESETS = {
    "smoke": (
        "CI check of every stage in seconds; its numbers mean nothing.",
        PointMassRecipeConfig(
            run_dir=Path("runs/point-mass-smoke"),
            episodes=(16, 40, 4),
            steps=8,
            alpha=0.1,
            pairs=10,
            world_model=WorldModelStage(
                RSSMConfig(32, stoch_dim=8, deter_dim=16, hidden_dim=16, channels=4),
                WorldModelTrainingConfig(steps=4, batch_size=4, slice_len=8),
            ),
            projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
            filter=FilterStage(
                replace(SMOKE_REACH_AVOID, next_margin=False),
                imagined_envs=16,
                horizon=4,
                single_image_starts=32,
                constraint_bank=32,
            ),
            grid=(5, 2),
        ),
    ),
    "quick": ("The default: a full run on a 2-core CPU.", PointMassRecipeConfig()),
}
