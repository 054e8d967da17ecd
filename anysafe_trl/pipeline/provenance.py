"""What each cached recipe artefact was made from, so that a stale one is remade, not reused.

Beside an artefact ``name`` a stage writes ``name.inputs.json``: the SHA-256 of each input file
(a dataset folder is represented by its ``metadata.json``), the stage's settings and, for a
finished artefact, the SHA-256 of the artefact itself. A later run reuses the artefact only
when all three match, so an artefact changed on disk since it was made is never reused. Settings
that change only when a stage saves or logs (`BOOKKEEPING`), never what it makes, are left
out at any depth.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from anysafe_trl._io import atomic_path


def digest(path: Path) -> str:
    """SHA-256 of a file, or of a folder's ``metadata.json``."""
    target = path / "metadata.json" if path.is_dir() else path
    sha = hashlib.sha256()
    with open(target, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()


BOOKKEEPING = frozenset({"checkpoint_every", "log_every", "image_every", "workers", "exact_resume"})


def _outcome(settings: Any) -> Any:
    """``settings`` without the `BOOKKEEPING` keys of its dicts, at any depth."""
    if isinstance(settings, dict):
        return {k: _outcome(v) for k, v in settings.items() if k not in BOOKKEEPING}
    if isinstance(settings, list):  # settings come through JSON: tuples are lists
        return [_outcome(v) for v in settings]
    return settings


def normalise(settings: Any) -> Any:
    """``settings`` as a sidecar records them: through JSON, without bookkeeping keys."""
    return _outcome(json.loads(json.dumps(settings, default=str)))


def record_path(artefact: Path) -> Path:
    """The sidecar ``NAME.inputs.json`` that records what ``artefact`` was made from."""
    return artefact.with_name(artefact.name + ".inputs.json")


def _record(inputs: Sequence[Path], settings: Any) -> dict:
    return {
        "inputs": {str(path.name): digest(path) for path in inputs},
        "settings": normalise(settings),
    }


class ArtefactChanged(RuntimeError):
    """An artefact's contents differ from the digest recorded when it was made."""


class RecordUnreadable(RuntimeError):
    """A sidecar ``name.inputs.json`` is not a record of what its artefact was made from."""


def read_record(sidecar: Path) -> dict:
    """The record in a sidecar file, checked for its shape.

    Raises:
        RecordUnreadable: the file is not JSON, or not an object with ``inputs`` (an object)
            and ``settings``. The message names the file and how to go on; nothing is removed.
    """
    artefact = sidecar.name.removesuffix(".inputs.json")
    remedy = f"restore it, or delete it to remake {artefact}"
    try:
        record = json.loads(sidecar.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RecordUnreadable(f"{sidecar} is not valid JSON ({err}); {remedy}.") from None
    if not (isinstance(record, dict) and isinstance(record.get("inputs"), dict)):
        raise RecordUnreadable(f"{sidecar} is not a record of inputs and settings; {remedy}.")
    if "settings" not in record:
        raise RecordUnreadable(f"{sidecar} records no settings; {remedy}.")
    return record


def check_records(run_dir: Path) -> None:
    """Read every sidecar under ``run_dir``, so that a corrupt one stops a run before any work.

    Raises:
        RecordUnreadable: see `read_record`.
    """
    for sidecar in sorted(Path(run_dir).rglob("*.inputs.json")):
        read_record(sidecar)


def _recorded(artefact: Path) -> dict | None:
    sidecar = record_path(artefact)
    return read_record(sidecar) if sidecar.exists() else None


def has_changed(artefact: Path) -> bool:
    """``True`` when ``artefact`` exists and differs from the digest recorded with it."""
    recorded = _recorded(artefact)
    if not artefact.exists() or recorded is None or "artefact" not in recorded:
        return False
    return digest(artefact) != recorded["artefact"]


def check_unchanged(artefact: Path) -> None:
    """Raise `ArtefactChanged` if ``artefact`` was changed since it was made.

    For readers of an artefact that do not remake it (a report reading ``metrics.json``).
    """
    if has_changed(artefact):
        raise ArtefactChanged(
            f"{artefact} has changed since it was written (its SHA-256 differs from the one "
            f"in {record_path(artefact).name}); run the stage that makes it again, with --redo."
        )


def is_current(artefact: Path, inputs: Sequence[Path], settings: Any) -> bool:
    """``True`` when ``artefact`` exists, unchanged, and was made from these inputs and settings.

    An artefact whose inputs are not all there is not current: it is remade once they are.
    """
    recorded = _recorded(artefact)
    if not artefact.exists() or recorded is None or not all(path.exists() for path in inputs):
        return False
    own = recorded.pop("artefact", None)
    if own is not None and digest(artefact) != own:
        return False
    return recorded == _record(inputs, settings)


def record_inputs(artefact: Path, inputs: Sequence[Path], settings: Any) -> None:
    """Write what the finished ``artefact`` was made from, and its digest (atomically).

    Later changes to the artefact's contents then make it stale (`has_changed`).

    Raises:
        FileNotFoundError: ``artefact`` does not exist yet.
    """
    record = {**_record(inputs, settings), "artefact": digest(artefact)}
    with atomic_path(record_path(artefact)) as staging:
        staging.write_text(json.dumps(record, indent=2))


def record_resumable(artefact: Path, inputs: Sequence[Path], settings: Any) -> None:
    """Write what a resumable ``artefact`` is made from, before its first checkpoint.

    No digest is recorded: the artefact changes at every checkpoint, and its own check (a
    checkpoint's digest) guards its contents.
    """
    with atomic_path(record_path(artefact)) as staging:
        staging.write_text(json.dumps(_record(inputs, settings), indent=2))
