"""Atomic, validated checkpoints: a half-written or mismatched file never loads silently."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from anysafe_trl._io import atomic_path

__all__ = ["CheckpointError", "load_checkpoint", "load_state_strict", "save_checkpoint"]

_FORMAT = "anysafe_trl.checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, of another kind, or does not fit the module."""


def save_checkpoint(path: str | os.PathLike, kind: str, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically: a temporary file renamed once complete.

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
    with atomic_path(path) as staging:
        torch.save({"format": _FORMAT, "kind": kind, **payload}, staging)
    return path


def load_checkpoint(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` and check what it holds.

    Args:
        path: the file.
        kind: the kind it must hold.

    Raises:
        CheckpointError: the file is missing, unreadable (truncated or corrupt), not a
            checkpoint of this library, or of another kind.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"No checkpoint at {path}.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"Checkpoint {path} cannot be read (truncated or corrupt): {err}"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise CheckpointError(f"{path} is not an anysafe_trl checkpoint.")
    if payload.get("kind") != kind:
        raise CheckpointError(f"{path} holds a {payload.get('kind')!r} checkpoint, not {kind!r}.")
    return payload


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
