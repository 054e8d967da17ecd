"""The task pieces most pixel tasks share, as a base class to inherit them from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from anysafe_trl.calibration import similar_pair_scores
from anysafe_trl.pipeline.artefacts import RunArtefacts
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.pipeline.stages import bank_rows, imagination_env
from anysafe_trl.pipeline.task import CalibrationFile, FilterVariant, PipelineConfig, Task
from anysafe_trl.transforms import ConstraintRelabel

__all__ = ["AnySafeConfig", "AnySafeDefaults", "ConstraintBank"]


class AnySafeConfig(PipelineConfig, Protocol):
    """A configuration `AnySafeDefaults` serves: the pipeline's, ``alpha``, ``eps``, ``pairs``.

    Examples:
        >>> from dataclasses import dataclass
        >>> from anysafe_trl.pipeline import FilterStage, RunOptions, WorldModelStage
        >>> @dataclass(frozen=True)
        ... class MyConfig(RunOptions):
        ...     alpha: float = 0.05
        ...     eps: float = 0.3
        ...     pairs: int = 150
        ...     world_model: WorldModelStage = WorldModelStage()
        ...     filter: FilterStage = FilterStage()
        ...     stages: tuple[str, ...] = ("collect",)
        >>> config: AnySafeConfig = MyConfig()  # a type checker accepts it
        >>> config.alpha, config.eps, config.pairs
        (0.05, 0.3, 150)
    """

    @property
    def alpha(self) -> float:
        """The calibration's miscoverage."""

    @property
    def eps(self) -> float:
        """The calibration's failure radius."""

    @property
    def pairs(self) -> int:
        """The calibration pairs (disjoint, one image per episode)."""


ConfigT = TypeVar("ConfigT", bound=AnySafeConfig)


@dataclass(frozen=True)
class ConstraintBank:
    """What the AnySafe filter's env draws its constraints from.

    Args:
        latents: ``[N, latent]`` single-image latents of training images.

    Examples:
        >>> import torch
        >>> ConstraintBank(torch.zeros(3, 8)).latents.shape
        torch.Size([3, 8])
    """

    latents: Tensor


class AnySafeDefaults(Task[ConfigT, ConstraintBank, FilterVariant], Generic[ConfigT]):
    """One calibrated AnySafe filter trained in imagination: five `Task` methods, inherited.

    A task that subclasses ``AnySafeDefaults[Config]`` writes only its settings, data, labels,
    evaluation and report. Its configuration needs ``alpha``, ``eps`` and ``pairs`` (the
    calibration's miscoverage, failure radius and pair count) beside the pipeline's fields
    (`AnySafeConfig`). What it gives:

    - ``calibration_files``: one threshold, ``calibration.pt``, at ``alpha`` and ``eps``;
    - ``calibration_scores``: ``pairs`` disjoint pairs of calibration images whose positions
      are closer than ``eps``: the first ``position_dims`` entries of the rows' ``label_key``;
    - ``filter_variants``: the filter ``anysafe``, calibrated and trained in imagination;
    - ``filter_inputs``: a `ConstraintBank` of ``filter.constraint_bank`` training images,
      drawn with the filter's seed ([`bank_rows`][anysafe_trl.pipeline.stages.bank_rows]);
    - ``filter_env``: the imagination env under the projector's cosine margin, with the
      constraints drawn from the bank, following the prior means.

    Attributes:
        label_key: the dataset entry that holds each image's privileged state.
        position_dims: how many of its first entries are the position the pairs compare
            (``None``: all of them).

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Config:
        ...     alpha: float = 0.1
        ...     eps: float = 0.3
        >>> [(file.name, file.alpha) for file in AnySafeDefaults.calibration_files(None, Config())]
        [('calibration.pt', 0.1)]
        >>> [variant.name for variant in AnySafeDefaults.filter_variants(None, Config())]
        ['anysafe']
    """

    label_key: str = "state"
    position_dims: int | None = None

    def calibration_files(self, config: ConfigT) -> list[CalibrationFile]:
        """One threshold, ``calibration.pt``."""
        return [CalibrationFile("calibration.pt", config.alpha, config.eps)]

    def calibration_scores(self, config: ConfigT, run: RunArtefacts) -> dict[float, Tensor]:
        """Scores of disjoint pairs of calibration images whose positions are within ``eps``."""
        dims = self.position_dims

        def similar(a: Tensor, b: Tensor) -> Tensor:
            return (a[..., :dims] - b[..., :dims]).norm(dim=-1) < config.eps

        rows = run.labelled("calibration", label_key=self.label_key)
        scores = similar_pair_scores(
            rows,
            run.margin,
            eps=config.eps,
            num_pairs=config.pairs,
            similar=similar,
            label_key=self.label_key,
        )
        return {config.eps: scores}

    def filter_variants(self, config: ConfigT) -> list[FilterVariant]:
        """AnySafe only."""
        return [FilterVariant("anysafe")]

    def filter_inputs(
        self, config: ConfigT, run: RunArtefacts, variants: list[FilterVariant]
    ) -> ConstraintBank:
        """A constraint bank of training images."""
        train = run.dataset["train"]
        rows = train[bank_rows(config.filter, len(train))]
        return ConstraintBank(encode_rows(run.world_model, rows)["latent"])

    def filter_env(
        self,
        config: ConfigT,
        variant: FilterVariant,
        inputs: ConstraintBank,
        run: RunArtefacts,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """Imagination under the projector's cosine margin."""
        if start_latents is None:
            raise ValueError(f"AnySafeDefaults: filter {variant.name!r} trains in imagination.")
        relabel = ConstraintRelabel(inputs.latents, run.margin, seed=config.filter.training.seed)
        return imagination_env(run.world_model, start_latents, relabel, config.filter, sample=False)
