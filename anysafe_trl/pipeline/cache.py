"""The cache of one stage's artefacts: reuse the current ones, remake the others losing nothing.

`StageCache` is the one wrapper every stage caches through. A current artefact is reused; a
stale one is set aside as ``.anysafe-previous.NAME`` until its replacement is finished, and put
back if the stage fails first; what a new artefact is made from is recorded beside it
(`anysafe_trl.pipeline.provenance`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.pipeline.graph import StageRecord
from anysafe_trl.pipeline.provenance import (
    has_changed,
    is_current,
    record_inputs,
    record_path,
    record_resumable,
)

__all__ = ["PREVIOUS_PREFIX", "StageCache", "replacing"]

# A stale artefact waits under this prefix until its replacement is finished (not a staging
# prefix: the cleanup at a run's start leaves it).
PREVIOUS_PREFIX = ".anysafe-previous."


def _move(source: Path, target: Path) -> None:
    """Rename an artefact and its record of inputs (a missing record leaves none behind)."""
    os.replace(source, target)
    if record_path(source).exists():
        os.replace(record_path(source), record_path(target))
    else:
        record_path(target).unlink(missing_ok=True)


def _remove(path: Path) -> None:
    path.unlink(missing_ok=True)
    record_path(path).unlink(missing_ok=True)


@contextmanager
def replacing(
    stage: str,
    paths: Sequence[Path],
    inputs: Sequence[Path],
    settings: Any,
    *,
    redo: bool,
    resumable: bool = True,
) -> Iterator[None]:
    """Make way for resumable artefacts without losing what was trained before.

    A current artefact (finished or partial) is kept, so that its training resumes. One made
    from other inputs or settings is set aside as ``.anysafe-previous.NAME`` until the block
    ends without an error, and what the new one is made from is recorded before its first
    checkpoint. If the block fails before the new artefact is written, the old one is put
    back, so that a setting that fails late loses nothing. An artefact set aside earlier that
    is current for these inputs and settings is put back instead of trained again.

    Args:
        stage: the stage's name, for the messages.
        paths: the stage's resumable artefacts.
        inputs: the files they are made from.
        settings: the settings they are made with.
        redo: remake them even when they are current.
        resumable: record the settings before the first checkpoint, so that an interrupted
            training resumes; ``False`` for a stage that records them once it has finished
            (its partial checkpoint is then never taken for a finished one).
    """
    set_aside = []
    for path in paths:
        previous = path.with_name(PREVIOUS_PREFIX + path.name)
        if not redo and is_current(path, inputs, settings):
            continue
        if not redo and is_current(previous, inputs, settings):
            print(f"[{stage}] putting back {path}, made from these inputs and settings before")
            _remove(path)
            _move(previous, path)
            continue
        if path.exists():
            print(f"[{stage}] {path} was made from other inputs or settings: retraining")
            if previous.exists():  # the first one set aside is kept: it may be the finished one
                _remove(path)
            else:
                _move(path, previous)
        if resumable:
            record_resumable(path, inputs, settings)
        set_aside.append((path, previous))
    try:
        yield
    except BaseException:
        for path, previous in set_aside:
            if previous.exists() and not path.exists():  # nothing of the new one was written
                _move(previous, path)
        raise
    for _, previous in set_aside:
        _remove(previous)


class StageCache:
    """The artefacts of one stage, reused when current and remade without losing the old ones.

    Args:
        stage: the stage's name, for the messages.
        record: the stage's artefacts, the inputs they are made from and its settings.
        redo: remake the artefacts even when they are current.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> record = StageRecord((folder / "scores.txt",), (), {"pairs": 10})
        >>> cache = StageCache("scores", record, redo=False)
        >>> cache.reusable()
        False
        >>> with cache.remaking():
        ...     _ = (folder / "scores.txt").write_text("0.1 0.2")
        >>> cache.reusable()  # doctest: +ELLIPSIS
        [scores] reusing .../scores.txt
        True
    """

    def __init__(self, stage: str, record: StageRecord, *, redo: bool) -> None:
        self.stage = stage
        self.record = record
        self.redo = redo

    def _current(self, path: Path) -> bool:
        return is_current(path, self.record.inputs, self.record.settings)

    def reusable(self) -> bool:
        """Whether every artefact is current; prints each one reused, or why the first is not."""
        for path in self.record.artefacts:
            if not self.redo and self._current(path):
                print(f"[{self.stage}] reusing {path}")
                continue
            if path.exists() and not self.redo:
                why = (
                    "has changed since it was written (its SHA-256 differs from the recorded one)"
                    if has_changed(path)
                    else "was made from other inputs or settings"
                )
                print(f"[{self.stage}] {path} {why}: remaking it")
            return False
        return True

    @contextmanager
    def remaking(self, *, resumable: bool = False) -> Iterator[None]:
        """Make way for the artefacts the block writes (`replacing`), then record them.

        Args:
            resumable: the block resumes a partial artefact (a training with checkpoints):
                what it is made from is recorded before the block, and a current partial one is
                kept for it. Otherwise each artefact is recorded once the block has finished.
        """
        record = self.record
        with replacing(
            self.stage,
            record.artefacts,
            record.inputs,
            record.settings,
            redo=self.redo,
            resumable=resumable,
        ):
            yield
        if not resumable:
            for path in record.artefacts:
                record_inputs(path, record.inputs, record.settings)

    def unfinished(self, load: Callable[[Path], Any]) -> list[Path]:
        """The artefacts ``load`` finds missing or partial (a `CheckpointError`).

        The others are reused, and printed as such.
        """
        todo = []
        for path in self.record.artefacts:
            try:
                load(path)
                print(f"[{self.stage}] reusing {path}")
            except CheckpointError:
                todo.append(path)
        return todo

    def remove_others(self, folder: Path, pattern: str, keep: Sequence[Path] | None = None) -> None:
        """Remove the files of ``folder`` matching ``pattern`` but not kept, with their records.

        After a change of settings (fewer calibration radii, another ground-truth grid) the
        files of the old settings would stay beside the new ones; they are cheap to remake, so
        they go.

        Args:
            folder: the folder to clean.
            pattern: the files the stage makes there.
            keep: the files to keep; the stage's artefacts by default.
        """
        kept = {path.name for path in (self.record.artefacts if keep is None else keep)}
        for path in sorted(Path(folder).glob(pattern)):
            if path.name not in kept and not path.name.endswith(".inputs.json"):
                print(f"[{self.stage}] removing {path}, made for other settings")
                _remove(path)
