"""What a task supplies to the shared stages of `anysafe_trl.pipeline.stages`.

A recipe is a task, a configuration and an evaluation. The shared stages collect the dataset,
train the world model and the projector, calibrate the threshold, train the filters and write
the report; they ask the task, through the small `Task` protocol, for each piece that
differs between tasks: the env's data, the labels, the constraint bank, the filters' envs and
the evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel


@dataclass(frozen=True)
class FilterVariant:
    """One safety filter a recipe trains and evaluates.

    Args:
        name: the filter's name; its checkpoint is ``filters/<name>.pt``.
        calibrated: whether its failure set is the calibrated threshold (``l <= delta``, the
            task's first calibration); if not, the margin's sign (``l <= 0``).
        imagined: whether it trains in the world model's imagination from the shared start
            latents; if not, the task's env is its training env (a privileged filter).
        latent_key: the key its networks read the state from.

    Examples:
        >>> FilterVariant("anysafe").calibrated
        True
        >>> FilterVariant("privileged", calibrated=False, imagined=False).imagined
        False
    """

    name: str
    calibrated: bool = True
    imagined: bool = True
    latent_key: str = "latent"


@dataclass
class ProjectorJob:
    """What the projector stage fits, and how its test correlation is measured.

    Args:
        rows: the rows the projector is fitted on, with ``label_key``.
        test_rows: held-out rows with ``"single_image"``, for the printed correlations.
        training: the projector's sizes and optimisation.
        similarity: ``similarity(label_a, label_b) -> [N]`` of the labels.
        label_key: the rows' label entry.
        row_weights: how often each row is drawn (``None``: uniformly).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(latent=torch.zeros(4, 8), label=torch.zeros(4, 2), batch_size=[4])
        >>> job = ProjectorJob(rows, rows, ProjectorTrainingConfig(), torch.cosine_similarity)
        >>> job.label_key
        'label'
    """

    rows: TensorDictBase
    test_rows: TensorDictBase
    training: ProjectorTrainingConfig
    similarity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    label_key: str = "label"
    row_weights: torch.Tensor | None = None


@dataclass(frozen=True)
class CalibrationFile:
    """One threshold the calibrate stage writes: its file in the run folder and its level.

    Args:
        name: the file's name in the run folder.
        alpha: the miscoverage level.
        eps: the failure radius its scores are drawn at (a key of the task's scores).

    Examples:
        >>> CalibrationFile("calibration.pt", alpha=0.005, eps=0.5).name
        'calibration.pt'
    """

    name: str
    alpha: float
    eps: float


class Task(Protocol):
    """What differs between recipes; the shared stages call it for each such piece.

    A task is any class with these methods; ``examples/own_pixel_task.py`` is a whole one, and
    the architecture page walks through writing one.

    Examples:
        >>> class OneFilter:  # one of the methods, as a task writes it
        ...     def filter_variants(self, config):
        ...         return [FilterVariant("anysafe"), FilterVariant("fixed", calibrated=False)]
        >>> [variant.name for variant in OneFilter().filter_variants(None)]
        ['anysafe', 'fixed']

    ``config`` is the recipe's configuration. The shared stages read its ``run_dir``,
    ``redo``, ``progress``, ``device``, ``world_model.training`` and ``filter`` (``training``,
    ``imagined_envs``, ``horizon``, ``single_image_starts`` and ``workers``) fields.

    Attributes:
        extra_inputs: run-folder artefacts of the task's own stages that its projector,
            calibration and filter pieces read (they are recorded as those stages' inputs).
    """

    extra_inputs: tuple[str, ...]

    def dataset_expectations(self, config: Any) -> dict:
        """The metadata a cached dataset must have to serve ``config``."""

    def collect(self, config: Any, target: Path) -> OfflineDataset:
        """Collect the world-model dataset into ``target``."""

    def world_model_config(self, config: Any, dataset: OfflineDataset | None) -> RSSMConfig:
        """The world model's sizes; sizes read from ``dataset`` are 0 when it is ``None``."""

    def settings(self, config: Any) -> Mapping[str, Any]:
        """What each stage's artefact is made from, beside its input files, by stage name.

        Holds ``"projector"``, ``"calibrate"``, ``"filter"``, ``"evaluate"`` and each of the
        task's own stages and cached artefacts (Dubins' ``"latent_fix_classifier"``, say).
        """

    def projector_job(self, config: Any, model: RSSMWorldModel) -> ProjectorJob:
        """The rows, labels and training of the failure projector."""

    def calibration_files(self, config: Any) -> list[CalibrationFile]:
        """The thresholds to calibrate; the first one is the calibrated filters' threshold."""

    def calibration_scores(
        self, config: Any, margin: nn.Module, model: RSSMWorldModel
    ) -> Mapping[float, torch.Tensor]:
        """Nonconformity scores of the calibration pairs, by failure radius."""

    def filter_variants(self, config: Any) -> list[FilterVariant]:
        """The filters to train and evaluate."""

    def filter_inputs(
        self,
        config: Any,
        model: RSSMWorldModel,
        dataset: OfflineDataset,
        variants: list[FilterVariant],
    ) -> dict:
        """What the filters' envs share (constraint bank, classifiers), computed once."""

    def filter_env(
        self,
        config: Any,
        variant: FilterVariant,
        inputs: dict,
        model: RSSMWorldModel,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """The env ``variant`` trains on; ``start_latents`` is ``None`` for a privileged one."""

    def evaluate(self, config: Any) -> dict:
        """Evaluate the trained filters; returns the metrics (figures go in the run folder)."""

    def report(self, config: Any, metrics: dict) -> list[str]:
        """The report's Markdown lines from the metrics; its figures go in the run folder."""
