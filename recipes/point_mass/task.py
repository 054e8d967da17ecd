"""The point mass as a `Task`: data, labels and calibration pairs."""

from __future__ import annotations

import functools
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import position_kernel_similarity
from anysafe_trl.pipeline import AnySafeDefaults, ProjectorJob, RunArtefacts, StageSettings
from anysafe_trl.tasks.point_mass import collect_point_mass_dataset
from recipes.point_mass.config import PointMassRecipeConfig
from recipes.point_mass.evaluate import evaluate_grid
from recipes.point_mass.report import report_lines


class PointMassTask(AnySafeDefaults[PointMassRecipeConfig]):
    """Positions label the projector; disjoint pairs closer than ``eps`` calibrate (inherited).

    Examples:
        >>> from recipes.point_mass.config import PRESETS
        >>> [file.name for file in PointMassTask().calibration_files(PRESETS["smoke"][1])]
        ['calibration.pt']
    """

    def settings(self, config: PointMassRecipeConfig) -> StageSettings:
        """The dataset's splits, the 32 px model without proprioception, and each stage's own."""
        return StageSettings(
            dataset={"episodes_per_split": _splits(config), "steps": config.steps},
            world_model=replace(
                config.world_model.model, image_size=32, proprio_dim=0, action_dim=2
            ),
            projector={**asdict(config.projector), "label_bandwidth": config.label_bandwidth},
            calibrate={"alpha": config.alpha, "eps": config.eps, "pairs": config.pairs},
            filter=asdict(config.filter),
            evaluate={"eps": config.eps, "grid": config.grid},
        )

    def collect(self, config: PointMassRecipeConfig, target: Path) -> OfflineDataset:
        """Random velocity commands from random starts, rendered."""
        return collect_point_mass_dataset(target, _splits(config), steps=config.steps)

    def projector_job(self, config: PointMassRecipeConfig, run: RunArtefacts) -> ProjectorJob:
        """Train-split latents labelled by the true position."""
        rows, test = (run.labelled(split, label_key="state") for split in ("train", "test"))
        similarity = functools.partial(position_kernel_similarity, bandwidth=config.label_bandwidth)
        return ProjectorJob(rows, test, config.projector, similarity, label_key="state")

    def evaluate(self, config: PointMassRecipeConfig, run: RunArtefacts) -> dict[str, Any]:
        """The grid evaluation (`evaluate_grid`)."""
        return evaluate_grid(config, run)

    def report(
        self, config: PointMassRecipeConfig, metrics: dict[str, Any], run: RunArtefacts
    ) -> list[str]:
        """The grid confusion table."""
        return report_lines(metrics)


def _splits(config: PointMassRecipeConfig) -> dict[str, int]:
    return dict(zip(("train", "calibration", "test"), config.episodes, strict=True))
