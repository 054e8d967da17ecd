"""Atomic, validated checkpoints: a partial, corrupt or mismatched file never loads silently."""

from __future__ import annotations

import hashlib
import io
import os
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

from anysafe_trl._io import atomic_path, require_free_space

__all__ = ["CheckpointError", "load_checkpoint", "load_state_strict", "save_checkpoint"]

_FORMAT = "anysafe_trl.checkpoint/2"
# Checkpoints of this format were written without a digest of their contents.
_FORMAT_WITHOUT_DIGEST = "anysafe_trl.checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, of another kind, or does not fit the module."""


def save_checkpoint(path: str | os.PathLike, kind: str, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically, with a SHA-256 digest of its serialised bytes.

    The file appears under its name only once complete (a temporary file is renamed), and
    [`load_checkpoint`][] refuses it if a single byte of the payload has changed since.

    Args:
        path: destination file.
        kind: what the checkpoint holds (for example ``"rssm_world_model"``); checked on load.
        payload: tensors, state dicts and plain Python values.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, torch
        >>> path = save_checkpoint(tempfile.mkdtemp() + "/w.pt", "demo", {"w": torch.ones(2)})
        >>> load_checkpoint(path, "demo")["w"]
        tensor([1., 1.])
        >>> load_checkpoint(path, "other")
        Traceback (most recent call last):
        ...
        anysafe_trl.checkpoints.CheckpointError: ... holds a 'demo' checkpoint, not 'other'.
    """
    path = Path(path)
    serialised = io.BytesIO()
    torch.save(_canonical(payload), serialised)
    data = serialised.getvalue()
    sealed = {"format": _FORMAT, "kind": kind, "sha256": _digest(data), "payload": data}
    require_free_space(path, len(data), _SPARE_BYTES, f"the checkpoint {path}")
    with atomic_path(path) as staging, open(staging, "wb") as handle:
        torch.save(sealed, handle)  # through a Python file, a full disk is an ENOSPC OSError
    return path


def _canonical(value: Any) -> Any:
    """``value`` with fresh containers and interned strings, so that equal payloads pickle alike.

    Pickle writes a second reference to the same object as a back-reference, so the bytes of a
    payload depended on which of its strings and tuples happened to be one object: the
    optimizer state of a resumed training (keys read back from a checkpoint) pickled
    differently from the uninterrupted one's. Tensors are kept as they are.
    """
    if isinstance(value, str):
        return sys.intern(value)
    if isinstance(value, dict):
        return type(value)((_canonical(key), _canonical(item)) for key, item in value.items())
    if isinstance(value, list):
        return [_canonical(item) for item in value]
    if isinstance(value, tuple):
        items = [_canonical(item) for item in value]
        return type(value)(*items) if hasattr(value, "_fields") else type(value)(items)
    return value


# Kept free beside a checkpoint's bytes, for its container and for other writers.
_SPARE_BYTES = 16 << 20


def load_checkpoint(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read a checkpoint written by [`save_checkpoint`][] and check what it holds.

    Args:
        path: the file.
        kind: the kind it must hold.

    Returns:
        The payload given to [`save_checkpoint`][], with ``"format"`` and ``"kind"``.

    Raises:
        CheckpointError: the file is missing, unreadable (truncated or corrupt), changed since
            it was written (its digest does not match), not a checkpoint of this library,
            written by a version that stored no digest, or of another kind.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"No checkpoint at {path}.")
    sealed = _read(path, path)
    if not isinstance(sealed, dict) or sealed.get("format") not in (
        _FORMAT,
        _FORMAT_WITHOUT_DIGEST,
    ):
        raise CheckpointError(f"{path} is not an anysafe_trl checkpoint.")
    if sealed["format"] == _FORMAT_WITHOUT_DIGEST:
        raise CheckpointError(
            f"{path} was written by an older version of anysafe_trl, with no digest to check "
            "its contents against; remake it (a recipe stage: run it again with --redo)."
        )
    if sealed.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {sealed.get('kind')!r} checkpoint, not {kind!r}.")
    data = sealed.get("payload")
    if not isinstance(data, bytes) or _digest(data) != sealed.get("sha256"):
        raise CheckpointError(
            f"Checkpoint {path} is corrupt: its contents do not match the digest written with "
            "them; remake it."
        )
    return {"format": _FORMAT, "kind": kind, **_read(io.BytesIO(data), path)}


def _read(source: Path | io.BytesIO, path: Path) -> Any:
    """``torch.load`` of a file or buffer, with an error naming ``path`` when it fails."""
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"Checkpoint {path} cannot be read (truncated or corrupt): {err}"
        ) from err


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def load_state_strict(
    module: nn.Module, state: dict[str, torch.Tensor], source: str | os.PathLike
) -> None:
    """Load a state dict that must match the module key for key and shape for shape.

    Args:
        module: the module to fill.
        state: its saved state dict.
        source: where the state came from, for the error message.

    Raises:
        CheckpointError: keys are missing or unexpected, or a shape differs (torch's strict
            loading names them).
    """
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(
            f"Checkpoint {source} does not fit {type(module).__name__}: {err}"
        ) from err
