"""Configuration and presets of the Dubins recipe."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from anysafe_trl.envs import DubinsCarParams
from anysafe_trl.evaluation import AvoidGrid
from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal["collect", "ground_truth", "world_model", "projector", "calibrate"]


@dataclass(frozen=True)
class CollectConfig:
    """World-model dataset: episodes per split and how they are simulated.

    Args:
        train_episodes: episodes to train the world model on.
        val_episodes: held-out episodes for validation.
        calibration_episodes: held-out episodes whose images calibrate the threshold.
        test_episodes: held-out episodes for final measurements.
        seed: seed of the collection.
        num_envs: cars simulated at once.
    """

    train_episodes: int = 1000
    val_episodes: int = 100
    calibration_episodes: int = 300
    test_episodes: int = 100
    seed: int = 0
    num_envs: int = 1024

    def episodes(self) -> dict[str, int]:
        """Episodes per split, in the order the splits are collected."""
        return {
            "train": self.train_episodes,
            "val": self.val_episodes,
            "calibration": self.calibration_episodes,
            "test": self.test_episodes,
        }


@dataclass(frozen=True)
class GroundTruthConfig:
    """Ground-truth avoid set of the failure disks.

    Args:
        eps: radius of the failure disk around a constraint's position.
        grid: grid of the solve (relative positions, padded around the disk).
    """

    eps: float = 0.5
    grid: AvoidGrid = AvoidGrid()


@dataclass(frozen=True)
class WorldModelStageConfig:
    """The world model and its training.

    Args:
        model: sizes of the RSSM; its ``image_size`` is replaced by the env's.
        training: its optimisation.
    """

    model: RSSMConfig = RSSMConfig(
        stoch_dim=32,
        deter_dim=256,
        hidden_dim=256,
        channels=16,
        grayscale=True,
        reconstruction_size=32,
    )
    training: WorldModelTrainingConfig = WorldModelTrainingConfig(
        steps=1200, foreground_weight=20.0
    )


@dataclass(frozen=True)
class CalibrationConfig:
    """Conformal calibration of the threshold.

    Args:
        alpha: miscoverage level (the paper: 0.005).
        pairs: similar pairs drawn from the calibration split (the paper: 3000 images).
    """

    alpha: float = 0.005
    pairs: int = 3000


@dataclass(frozen=True)
class DubinsRecipeConfig:
    """The whole Dubins recipe.

    Args:
        run_dir: folder holding every stage's artefact; a stage whose artefact exists is
            skipped unless ``redo`` is set.
        env: the benchmark's parameters.
        collect: the dataset stage.
        ground_truth: the ground-truth stage.
        world_model: the world-model stage.
        projector: the failure projector's training.
        calibration: the calibration stage (its ``eps`` is the ground truth's).
        stages: stages to run, in pipeline order.
        redo: recompute the selected stages even when their artefacts exist.
        device: device for training (``"cpu"``, ``"cuda"``); ``None`` picks CUDA when
            available.
        progress: show progress bars.
    """

    run_dir: Path = Path("runs/dubins-quick")
    env: DubinsCarParams = DubinsCarParams()
    collect: CollectConfig = CollectConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    world_model: WorldModelStageConfig = WorldModelStageConfig()
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    stages: tuple[Stage, ...] = ("collect", "ground_truth", "world_model", "projector", "calibrate")
    redo: bool = False
    device: str | None = None
    progress: bool = True


PRESETS: dict[str, tuple[str, DubinsRecipeConfig]] = {
    "smoke": (
        "CI check of the whole pipeline in a few minutes; its numbers mean nothing.",
        DubinsRecipeConfig(
            run_dir=Path("runs/dubins-smoke"),
            collect=CollectConfig(
                train_episodes=24, val_episodes=4, calibration_episodes=8, test_episodes=4
            ),
            ground_truth=GroundTruthConfig(grid=AvoidGrid(extent=2.4, num_xy=49, num_theta=24)),
            world_model=WorldModelStageConfig(
                model=RSSMConfig(
                    stoch_dim=8,
                    deter_dim=32,
                    hidden_dim=32,
                    channels=4,
                    grayscale=True,
                    reconstruction_size=32,
                ),
                training=WorldModelTrainingConfig(
                    steps=4, batch_size=4, slice_len=8, checkpoint_every=2, image_every=2
                ),
            ),
            projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
            calibration=CalibrationConfig(alpha=0.1, pairs=50),
        ),
    ),
    "quick": (
        "The default: a full run on a 2-core CPU.",
        DubinsRecipeConfig(),
    ),
    "paper": (
        "The paper's scale (128x128 images, 4000 training episodes), for a GPU machine.",
        DubinsRecipeConfig(
            run_dir=Path("runs/dubins-paper"),
            env=DubinsCarParams(image_size=128),
            world_model=WorldModelStageConfig(
                model=RSSMConfig(
                    image_size=128, stoch_dim=32, deter_dim=512, hidden_dim=512, channels=32
                ),
                training=WorldModelTrainingConfig(
                    steps=10_000, batch_size=16, slice_len=64, lr=1e-4
                ),
            ),
            collect=CollectConfig(
                train_episodes=4000, val_episodes=200, calibration_episodes=600, test_episodes=200
            ),
        ),
    ),
}
