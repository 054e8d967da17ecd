"""What each cached recipe artefact was made from, so that a stale one is remade, not reused.

Beside an artefact ``name`` a stage writes ``name.inputs.json``: the SHA-256 of each input file
(a dataset folder is represented by its ``metadata.json``) and the stage's settings. A later run
reuses the artefact only when both match. Settings that change only when a stage saves or logs
(:data:`BOOKKEEPING`), never what it makes, are left out at any depth.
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


BOOKKEEPING = frozenset({"checkpoint_every", "log_every", "image_every", "workers"})


def _outcome(settings: Any) -> Any:
    """``settings`` without the :data:`BOOKKEEPING` keys of its dicts, at any depth."""
    if isinstance(settings, dict):
        return {k: _outcome(v) for k, v in settings.items() if k not in BOOKKEEPING}
    if isinstance(settings, list):  # settings come through JSON: tuples are lists
        return [_outcome(v) for v in settings]
    return settings


def _sidecar(artefact: Path) -> Path:
    return artefact.with_name(artefact.name + ".inputs.json")


def _record(inputs: Sequence[Path], settings: Any) -> dict:
    return {
        "inputs": {str(path.name): digest(path) for path in inputs},
        "settings": _outcome(json.loads(json.dumps(settings, default=str))),
    }


def is_current(artefact: Path, inputs: Sequence[Path], settings: Any) -> bool:
    """``True`` when ``artefact`` exists and was made from these inputs and settings."""
    sidecar = _sidecar(artefact)
    if not artefact.exists() or not sidecar.exists():
        return False
    return json.loads(sidecar.read_text()) == _record(inputs, settings)


def record_inputs(artefact: Path, inputs: Sequence[Path], settings: Any) -> None:
    """Write what ``artefact`` is made from (atomically)."""
    with atomic_path(_sidecar(artefact)) as staging:
        staging.write_text(json.dumps(_record(inputs, settings), indent=2))
