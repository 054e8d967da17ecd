"""The artefacts of one run folder, as the stages made them: the one place that knows its layout.

The stages write their artefacts through it and hand it to the task, so a task reads the world
model, the dataset, the projector, the thresholds and the filters without opening a path of
the run folder itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

from tensordict import TensorDict

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import CosineMargin, FailureProjector, labelled_latents, load_projector
from anysafe_trl.objectives import SafetyNetworks, load_safety_networks
from anysafe_trl.pipeline.task import CalibrationFile, FilterVariant
from anysafe_trl.world_models import RSSMWorldModel, load_world_model

__all__ = ["RunArtefacts"]


class RunArtefacts:
    """The artefacts of one run, each loaded from the run folder when first asked for.

    Args:
        run_dir: the run folder.
        dataset_expectations: the metadata the dataset must have (it is checked on loading).
        calibrations: the run's thresholds; the first one is the calibrated filters'.

    Examples:
        >>> threshold = CalibrationFile("calibration.pt", alpha=0.1, eps=0.3)
        >>> run = RunArtefacts("runs/demo", calibrations=[threshold])
        >>> run.filter_path("anysafe").as_posix()
        'runs/demo/filters/anysafe.pt'
        >>> run.output("grid.png").as_posix()
        'runs/demo/grid.png'
        >>> run.world_model
        Traceback (most recent call last):
        ...
        FileNotFoundError: runs/demo/world_model.pt is missing: run the world_model stage first.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        dataset_expectations: Mapping[str, Any] | None = None,
        calibrations: Sequence[CalibrationFile] = (),
    ) -> None:
        self.run_dir = Path(run_dir)
        self.dataset_expectations = dict(dataset_expectations or {})
        self.calibrations = tuple(calibrations)

    def reopened(self) -> RunArtefacts:
        """The same run folder with nothing loaded yet (to hand to another process)."""
        return RunArtefacts(
            self.run_dir,
            dataset_expectations=self.dataset_expectations,
            calibrations=self.calibrations,
        )

    @property
    def dataset_path(self) -> Path:
        """The collected dataset's folder."""
        return self.run_dir / "dataset"

    @property
    def world_model_path(self) -> Path:
        """The world model's checkpoint."""
        return self.run_dir / "world_model.pt"

    @property
    def projector_path(self) -> Path:
        """The failure projector's checkpoint."""
        return self.run_dir / "projector.pt"

    @property
    def calibration_paths(self) -> tuple[Path, ...]:
        """The thresholds' files, in the task's order."""
        return tuple(self.run_dir / file.name for file in self.calibrations)

    @property
    def filters_path(self) -> Path:
        """The folder of the filters' checkpoints."""
        return self.run_dir / "filters"

    @property
    def metrics_path(self) -> Path:
        """The evaluation's metrics."""
        return self.run_dir / "metrics.json"

    def filter_path(self, variant: FilterVariant | str) -> Path:
        """The checkpoint of one filter."""
        name = variant if isinstance(variant, str) else variant.name
        return self.filters_path / f"{name}.pt"

    def own(self, stage: str) -> Path:
        """The artefact of one of the task's own stages (a file or a folder named after it)."""
        return self.run_dir / stage

    def output(self, name: str) -> Path:
        """A file the evaluation or the report writes into the run folder (a figure, say)."""
        return self.run_dir / name

    def _existing(self, path: Path, stage: str) -> Path:
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: run the {stage} stage first.")
        return path

    @cached_property
    def dataset(self) -> OfflineDataset:
        """The collected dataset, checked against the expected metadata."""
        path = self._existing(self.dataset_path, "collect")
        return OfflineDataset.load(path, expect=self.dataset_expectations)

    @cached_property
    def world_model(self) -> RSSMWorldModel:
        """The trained world model."""
        return load_world_model(self._existing(self.world_model_path, "world_model"))

    @cached_property
    def projector(self) -> FailureProjector:
        """The trained failure projector."""
        return load_projector(self._existing(self.projector_path, "projector"))

    @property
    def margin(self) -> CosineMargin:
        """The projector's cosine margin ``l(z, c)``."""
        return CosineMargin(self.projector)

    def threshold(self, file: CalibrationFile | None = None) -> CalibrationResult:
        """One calibrated threshold; the first of the task's by default."""
        if file is None:
            if not self.calibrations:
                raise ValueError("RunArtefacts: this run has no calibration files.")
            file = self.calibrations[0]
        return CalibrationResult.load(self._existing(self.run_dir / file.name, "calibrate"))

    def networks(self, variant: FilterVariant | str) -> SafetyNetworks:
        """The trained networks of one filter."""
        return load_safety_networks(self._existing(self.filter_path(variant), "filter"))

    def labelled(self, split: str, *, label_key: str) -> TensorDict:
        """Posterior and single-image latents of a dataset split, with its ``label_key`` entry."""
        return labelled_latents(self.world_model, self.dataset[split], label_key=label_key)
