"""The task pieces most pixel tasks share, as a base class to inherit them from."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from anysafe_trl.data import OfflineDataset
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.pipeline.stages import bank_rows, imagination_env, load_run_margin
from anysafe_trl.pipeline.task import CalibrationFile, FilterVariant
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMWorldModel

__all__ = ["AnySafeDefaults"]


class AnySafeDefaults:
    """One calibrated AnySafe filter trained in imagination: four `Task` methods, inherited.

    A task that subclasses it writes only its data, labels, calibration pairs, settings,
    evaluation and report. Its configuration needs ``alpha`` and ``eps`` (the calibration's
    miscoverage and failure radius) and a ``filter`` `FilterStage`. What it gives:

    - ``calibration_files``: one threshold, ``calibration.pt``, at ``alpha`` and ``eps``;
    - ``filter_variants``: the filter ``anysafe``, calibrated and trained in imagination;
    - ``filter_inputs``: a constraint bank of ``filter.constraint_bank`` training images,
      drawn with the filter's seed ([`bank_rows`][anysafe_trl.pipeline.stages.bank_rows]);
    - ``filter_env``: the imagination env under the projector's cosine margin, with the
      constraints drawn from the bank, following the prior means.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Config:
        ...     alpha: float = 0.1
        ...     eps: float = 0.3
        >>> class MyTask(AnySafeDefaults):
        ...     pass  # with its own collect, projector_job, calibration_scores, evaluate ...
        >>> [(file.name, file.alpha) for file in MyTask().calibration_files(Config())]
        [('calibration.pt', 0.1)]
        >>> [variant.name for variant in MyTask().filter_variants(Config())]
        ['anysafe']
    """

    extra_inputs: tuple[str, ...] = ()

    def calibration_files(self, config: Any) -> list[CalibrationFile]:
        """One threshold, ``calibration.pt``."""
        return [CalibrationFile("calibration.pt", config.alpha, config.eps)]

    def filter_variants(self, config: Any) -> list[FilterVariant]:
        """AnySafe only."""
        return [FilterVariant("anysafe")]

    def filter_inputs(
        self,
        config: Any,
        model: RSSMWorldModel,
        dataset: OfflineDataset,
        variants: list[FilterVariant],
    ) -> dict:
        """A constraint bank of training images."""
        train = dataset["train"]
        return {"bank": encode_rows(model, train[bank_rows(config, len(train))])["latent"]}

    def filter_env(
        self,
        config: Any,
        variant: FilterVariant,
        inputs: dict,
        model: RSSMWorldModel,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """Imagination under the projector's cosine margin."""
        margin, seed = load_run_margin(config), config.filter.training.seed
        relabel = ConstraintRelabel(inputs["bank"], margin, seed=seed)
        return imagination_env(model, start_latents, relabel, config.filter, sample=False)
