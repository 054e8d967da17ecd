"""`Recipe`: a task's pipeline, from the stage declarations.

The shared stages of `anysafe_trl.pipeline.stages`, declared as `StageSpec`s and bound to the
task, with the task's own stages; the order, records, the check before a run and the readers
all come from the declarations.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Generic

from anysafe_trl.pipeline.artefacts import RunArtefacts
from anysafe_trl.pipeline.graph import StageRecord, StageSpec
from anysafe_trl.pipeline.provenance import ArtefactChanged, is_current
from anysafe_trl.pipeline.runs import run_stages
from anysafe_trl.pipeline.stages import (
    calibrate,
    collect,
    evaluate,
    projector,
    report,
    train_filters,
    world_model,
    world_model_settings,
)
from anysafe_trl.pipeline.task import ConfigT, Task

__all__ = ["Recipe"]


class Recipe(Generic[ConfigT]):
    """A task's pipeline: the shared stages bound to it, with the task's own.

    The stages run in pipeline order: the declaration order (collect, the task's own stages,
    then the shared ones), with each stage after every stage whose artefacts it reads.

    Args:
        task: the recipe's task.
        own: the task's own stages (a ground truth, constraint scenes).

    Examples:
        >>> def ground_truth(config, run, record):  # a task's own stage: makes its artefact
        ...     return record.artefacts[0]
        >>> own = StageSpec("ground_truth", ground_truth, "avoid sets", read_by=("evaluate",))
        >>> recipe = Recipe(task=None, own=[own])
        >>> list(recipe.stages)  # doctest: +NORMALIZE_WHITESPACE
        ['collect', 'ground_truth', 'world_model', 'projector', 'calibrate', 'filter',
         'evaluate', 'report']
        >>> recipe.readers()["ground_truth"]
        ('evaluate',)
    """

    def __init__(
        self, task: Task[ConfigT, Any, Any], own: Sequence[StageSpec[ConfigT]] = ()
    ) -> None:
        self.task = task
        self.specs = self._declare(task, own)
        self.stages: dict[str, Callable[[ConfigT], Path]] = {
            name: functools.partial(self._make, name) for name in self.specs
        }

    @staticmethod
    def _declare(
        task: Task[ConfigT, Any, Any], own: Sequence[StageSpec[ConfigT]]
    ) -> dict[str, StageSpec[ConfigT]]:
        """The shared stages bound to ``task``, and ``own``, with their readers, in order."""
        settings = lambda name: lambda config: getattr(task.settings(config), name)  # noqa: E731
        bound = lambda stage: functools.partial(stage, task)  # noqa: E731
        first = "collect", "world_model"
        specs = [
            StageSpec(
                "collect",
                bound(collect),
                "dataset/",
                artefacts=lambda config, run: (run.dataset_path,),
                settings=settings("dataset"),
            ),
            *own,
            StageSpec(
                "world_model",
                bound(world_model),
                "world_model.pt",
                reads=("collect",),
                artefacts=lambda config, run: (run.world_model_path,),
                settings=functools.partial(world_model_settings, task),
                recorded=True,
            ),
            StageSpec(
                "projector",
                bound(projector),
                "projector.pt",
                reads=first,
                artefacts=lambda config, run: (run.projector_path,),
                settings=settings("projector"),
                recorded=True,
            ),
            StageSpec(
                "calibrate",
                bound(calibrate),
                "calibration*.pt (one per threshold)",
                reads=(*first, "projector"),
                artefacts=lambda config, run: run.calibration_paths,
                settings=settings("calibrate"),
                recorded=True,
            ),
            StageSpec(
                "filter",
                bound(train_filters),
                "filters/<name>.pt",
                reads=(*first, "projector"),
                artefacts=lambda config, run: tuple(
                    run.filter_path(variant) for variant in task.filter_variants(config)
                ),
                settings=settings("filter"),
                recorded=True,
            ),
            StageSpec(
                "evaluate",
                bound(evaluate),
                "metrics.json",
                reads=(*first, "projector", "calibrate", "filter"),
                artefacts=lambda config, run: (run.metrics_path,),
                settings=settings("evaluate"),
                recorded=True,
            ),
            StageSpec(
                "report", bound(report), "report.md", reads=("evaluate",), artefacts=lambda c, r: ()
            ),
        ]
        names = [spec.name for spec in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"Recipe: stage names must be unique, got {names}.")
        readers: dict[str, list[str]] = {spec.name: [] for spec in specs}
        for spec in specs:
            for name in spec.read_by:
                if name not in readers:
                    raise ValueError(
                        f"Recipe: stage {spec.name!r} is read by an unknown stage {name!r}."
                    )
                readers[name].append(spec.name)
        waiting = []
        for spec in specs:
            unknown = set(spec.reads) - set(names)
            if unknown:
                raise ValueError(
                    f"Recipe: stage {spec.name!r} reads unknown stages {sorted(unknown)}."
                )
            extra = tuple(name for name in readers[spec.name] if name not in spec.reads)
            waiting.append(dataclasses.replace(spec, reads=(*spec.reads, *extra)))
        # Pipeline order: declaration order, each stage after the stages it reads.
        declared: dict[str, StageSpec[ConfigT]] = {}
        while waiting:
            ready = next((s for s in waiting if set(s.reads) <= set(declared)), None)
            if ready is None:
                raise ValueError(
                    f"Recipe: the stages {[s.name for s in waiting]} read each other in a cycle."
                )
            declared[ready.name] = ready
            waiting.remove(ready)
        return declared

    def artefacts(self, config: ConfigT) -> RunArtefacts:
        """The run folder's artefacts for ``config``."""
        settings = self.task.settings(config)
        return RunArtefacts(
            config.run_dir,
            dataset_expectations=settings.dataset,
            calibrations=self.task.calibration_files(config),
        )

    def readers(self) -> dict[str, tuple[str, ...]]:
        """The stages that read each stage's artefacts, in pipeline order."""
        return {
            name: tuple(other for other, spec in self.specs.items() if name in spec.reads)
            for name in self.specs
        }

    def settings(self, config: ConfigT) -> dict[str, Any]:
        """What each stage records its artefacts are made from, by stage (inputs aside)."""
        return {name: spec.settings(config) for name, spec in self.specs.items()}

    def record(self, config: ConfigT, name: str, run: RunArtefacts | None = None) -> StageRecord:
        """One stage's record: its artefacts, the artefacts of the stages it reads, its settings.

        ``run`` is the run's `RunArtefacts` (made from ``config`` if not given).
        """
        run = self.artefacts(config) if run is None else run
        spec = self.specs[name]
        inputs = tuple(path for read in spec.reads for path in self.specs[read].paths(config, run))
        return StageRecord(spec.paths(config, run), inputs, spec.settings(config))

    def records(self, config: ConfigT) -> dict[str, StageRecord]:
        """Every stage's `record`, in pipeline order."""
        run = self.artefacts(config)
        return {name: self.record(config, name, run) for name in self.specs}

    def _make(self, name: str, config: ConfigT) -> Path:
        run = self.artefacts(config)
        return self.specs[name].make(config, run, self.record(config, name, run))

    def check_inputs(self, config: ConfigT) -> None:
        """Refuse a run whose stages would read an artefact that is stale for ``config``.

        Walking the pipeline in order, an artefact is stale when its record differs from what
        ``config`` makes it from, or when it reads an artefact that is stale or that a stage
        of this run remakes. A stage of this run may remake a stale artefact of its own, but
        not read one that another stage, left out of ``--stages``, would have to remake.

        Raises:
            ArtefactChanged: a stage would read a stale artefact; the message names it and
                the stage that remakes it.
        """
        changing: set[Path] = set()  # remade by this run
        stale: dict[Path, str] = {}  # stale, left out of this run: the first stage to remake
        records = self.records(config)
        for name, spec in self.specs.items():
            record = records[name]
            if name in config.stages:
                for path in record.inputs:
                    if path in stale:
                        raise ArtefactChanged(
                            f"the {name} stage would read {path}, which is missing or stale for "
                            f"these settings; add {stale[path]} and the stages after it to "
                            "--stages (or leave --stages out)."
                        )
            if not spec.recorded:
                continue
            upstream = [stale[path] for path in record.inputs if path in stale]
            current = not (config.redo and name in config.stages) and all(
                is_current(path, record.inputs, record.settings) for path in record.artefacts
            )
            if current and not upstream and not changing.intersection(record.inputs):
                continue
            for path in record.artefacts:
                if name in config.stages:
                    changing.add(path)
                else:
                    stale[path] = upstream[0] if upstream else name

    def run(self, config: ConfigT) -> dict[str, Path]:
        """Run the stages in ``config.stages``, in pipeline order; returns their artefacts.

        Before any stage, [`check_inputs`][anysafe_trl.pipeline.Recipe.check_inputs]
        refuses a run that would read a stale artefact.
        """
        return run_stages(self.stages, config, check=self.check_inputs)
