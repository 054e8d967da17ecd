"""What a task supplies to the shared stages of `anysafe_trl.pipeline.stages`.

A recipe is a task, a configuration and an evaluation. The shared stages collect the dataset,
train the world model and the projector, calibrate the threshold, train the filters and write
the report; they ask the task, through the `Task` base class, for each piece that differs
between tasks: the env's data, the labels, the constraint bank, the filters' envs and the
evaluation.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Generic, Protocol, TypeVar

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.pipeline.config import FilterStage, WorldModelStage
from anysafe_trl.world_models import RSSMConfig

if TYPE_CHECKING:
    from anysafe_trl.pipeline.artefacts import RunArtefacts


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


class PipelineConfig(Protocol):
    """The fields of a recipe's configuration that the shared stages read.

    A frozen dataclass that inherits `RunOptions` and has ``world_model``, ``filter`` and
    ``stages`` fields is one; the recipes' configurations are.

    Examples:
        >>> from dataclasses import dataclass
        >>> from anysafe_trl.pipeline import FilterStage, RunOptions, WorldModelStage
        >>> @dataclass(frozen=True)
        ... class MyConfig(RunOptions):
        ...     world_model: WorldModelStage = WorldModelStage()
        ...     filter: FilterStage = FilterStage()
        ...     stages: tuple[str, ...] = ("collect",)
        >>> config: PipelineConfig = MyConfig()  # a type checker accepts it
        >>> config.filter.horizon
        16
    """

    @property
    def run_dir(self) -> Path:
        """The run folder."""

    @property
    def redo(self) -> bool:
        """Remake the selected stages' artefacts even when current."""

    @property
    def device(self) -> str | None:
        """The training device (``None``: CUDA where there is one)."""

    @property
    def threads(self) -> int | None:
        """Torch's intra-op threads (``None``: as many as are free when the run starts)."""

    @property
    def progress(self) -> bool:
        """Show progress bars."""

    @property
    def stages(self) -> tuple[str, ...]:
        """The stages to run."""

    @property
    def world_model(self) -> WorldModelStage:
        """The world model's sizes and training."""

    @property
    def filter(self) -> FilterStage:
        """The filter stage's settings."""


ConfigT = TypeVar("ConfigT", bound=PipelineConfig)
InputsT = TypeVar("InputsT")
VariantT = TypeVar("VariantT", bound=FilterVariant)


@dataclass(frozen=True)
class StageSettings:
    """What each shared stage's artefact is made from, beside the artefacts it reads.

    A stale record remakes the artefact, so a setting belongs to each stage that reads it:
    ``tests/test_provenance_walk.py`` checks that changing any field of a recipe's
    configuration remakes exactly the stages that read it.

    Args:
        dataset: the metadata a cached dataset must have (as JSON reads it back).
        world_model: the world model's sizes, with those the env fixes (image, proprioception,
            action and auxiliary-target sizes); the stage adds its training settings.
        projector: what the projector is fitted with.
        calibrate: what the calibration pairs are drawn with.
        filter: what the filters are trained with.
        evaluate: what the evaluation measures with.

    The task's own stages declare their settings in their `StageSpec`.

    Examples:
        >>> StageSettings(dataset={"steps": 8}, world_model=RSSMConfig()).evaluate is None
        True
    """

    dataset: dict[str, object]
    world_model: RSSMConfig
    projector: object = None
    calibrate: object = None
    filter: object = None
    evaluate: object = None


class Task(ABC, Generic[ConfigT, InputsT, VariantT]):
    """What differs between recipes; the shared stages call it for each such piece.

    A task subclasses ``Task[Config, FilterInputs, Variant]``: its configuration class, what
    its filters' envs share, and its `FilterVariant` class. Every method that needs what an
    earlier stage made is handed the `RunArtefacts` of the run, so a task never opens a path
    of the run folder itself. ``examples/own_pixel_task.py`` is a whole task, and the
    architecture page walks through writing one.

    Examples:
        >>> class OneFilter(Task):  # one of the methods, as a task writes it
        ...     def filter_variants(self, config):
        ...         return [FilterVariant("anysafe"), FilterVariant("fixed", calibrated=False)]
        >>> OneFilter.filter_variants(None, None)[1].calibrated
        False
    """

    @abstractmethod
    def settings(self, config: ConfigT) -> StageSettings:
        """What each shared stage's artefact is made from, beside the artefacts it reads."""

    @abstractmethod
    def collect(self, config: ConfigT, target: Path) -> OfflineDataset:
        """Collect the world-model dataset into ``target``."""

    @abstractmethod
    def projector_job(self, config: ConfigT, run: RunArtefacts) -> ProjectorJob:
        """The rows, labels and training of the failure projector."""

    @abstractmethod
    def calibration_files(self, config: ConfigT) -> list[CalibrationFile]:
        """The thresholds to calibrate; the first one is the calibrated filters' threshold."""

    @abstractmethod
    def calibration_scores(self, config: ConfigT, run: RunArtefacts) -> Mapping[float, Tensor]:
        """Nonconformity scores of the calibration pairs, by failure radius."""

    @abstractmethod
    def filter_variants(self, config: ConfigT) -> list[VariantT]:
        """The filters to train and evaluate."""

    @abstractmethod
    def filter_inputs(
        self, config: ConfigT, run: RunArtefacts, variants: list[VariantT]
    ) -> InputsT:
        """What the filters' envs share (constraint bank, classifiers), computed once."""

    @abstractmethod
    def filter_env(
        self,
        config: ConfigT,
        variant: VariantT,
        inputs: InputsT,
        run: RunArtefacts,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """The env ``variant`` trains on; ``start_latents`` is ``None`` for a privileged one."""

    @abstractmethod
    def evaluate(self, config: ConfigT, run: RunArtefacts) -> dict[str, object]:
        """Evaluate the trained filters; returns the metrics (figures go to ``run.output``)."""

    @abstractmethod
    def report(self, config: ConfigT, metrics: dict[str, object], run: RunArtefacts) -> list[str]:
        """The report's Markdown lines from the metrics; figures go to ``run.output``."""
