"""A stage of a recipe, declared once: what it reads, what it writes, its settings, its function.

`anysafe_trl.pipeline.Recipe` derives from the declarations the stage order, each artefact's
record of what it was made from, the check before a run, and the stage graph of the docs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic

from anysafe_trl.pipeline.artefacts import RunArtefacts
from anysafe_trl.pipeline.task import ConfigT

__all__ = ["StageRecord", "StageSpec"]


@dataclass(frozen=True)
class StageRecord:
    """What one stage makes, from which artefacts, with which settings.

    A recorded stage writes it beside each of its artefacts; a stale record remakes them.

    Args:
        artefacts: the paths the stage writes (its `StageSpec.artefacts`).
        inputs: the artefacts of the stages it reads.
        settings: its settings.

    Examples:
        >>> StageRecord((Path("runs/demo/projector.pt"),), (), {"steps": 20}).settings
        {'steps': 20}
    """

    artefacts: tuple[Path, ...]
    inputs: tuple[Path, ...]
    settings: Any


def _nothing(config: Any) -> None:
    return None


@dataclass(frozen=True)
class StageSpec(Generic[ConfigT]):
    """One stage of a recipe, declared once.

    Args:
        name: the stage's name (``--stages`` takes it).
        make: ``make(config, run, record)`` makes the stage's artefacts (or reuses current
            ones) from the `RunArtefacts` and its `StageRecord`, and returns the main one's
            path.
        writes: what the stage writes, in words, for the stage graph.
        reads: the stages whose artefacts it reads; each is an input of its record.
        read_by: stages that read this one's artefacts, beside the stages that name it in
            their ``reads`` (a task's own stage names the shared stages that read it).
        artefacts: ``artefacts(config, run)``: the paths its readers record as inputs; by
            default ``run.own(name)``.
        settings: ``settings(config)``: what its artefacts are made from, beside the
            artefacts it reads.
        recorded: whether its ``make`` records, beside each artefact, what it was made from
            (through `StageCache`); the check before a run then knows when they are stale.

    Examples:
        >>> def ground_truth(config, run, record):  # a task's own stage: makes its artefact
        ...     return record.artefacts[0]
        >>> spec = StageSpec("ground_truth", ground_truth, "avoid sets", read_by=("evaluate",))
        >>> spec.paths(None, RunArtefacts("runs/demo"))[0].as_posix()
        'runs/demo/ground_truth'
    """

    name: str
    make: Callable[[ConfigT, RunArtefacts, StageRecord], Path]
    writes: str
    reads: tuple[str, ...] = ()
    read_by: tuple[str, ...] = ()
    artefacts: Callable[[ConfigT, RunArtefacts], tuple[Path, ...]] | None = None
    settings: Callable[[ConfigT], Any] = _nothing
    recorded: bool = False

    def paths(self, config: ConfigT, run: RunArtefacts) -> tuple[Path, ...]:
        """The stage's artefacts for ``config``."""
        if self.artefacts is None:
            return (run.own(self.name),)
        return self.artefacts(config, run)
