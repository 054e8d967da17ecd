"""Input checks shared by the library's functions, with errors that name what is missing."""

from __future__ import annotations

from collections.abc import Iterable

from tensordict import TensorDictBase


def require_entries(rows: TensorDictBase, keys: Iterable[str], caller: str) -> None:
    """Raise a ``KeyError`` naming the first of ``keys`` that ``rows`` lacks, and what it has."""
    for key in keys:
        if key not in rows.keys():
            raise KeyError(
                f"{caller}: the rows have no {key!r} entry (they have "
                f"{sorted(map(str, rows.keys()))})."
            )


def require_count(value: object, name: str, caller: str) -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``value`` is an int >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{caller}: {name} must be an int >= 1, got {value!r}.")


def require_counts(config: object, *names: str) -> None:
    """Raise a ``ValueError`` naming the first field of ``config`` that is not an int >= 1."""
    for name in names:
        require_count(getattr(config, name), name, type(config).__name__)


def require_positive(config: object, *names: str) -> None:
    """Raise a ``ValueError`` naming the first field of ``config`` that is not a number > 0."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise ValueError(f"{type(config).__name__}: {name} must be > 0, got {value!r}.")


def require_level(config: object, name: str, value: float) -> None:
    """Raise a ``ValueError`` unless ``value`` (field ``name`` of ``config``) is in ``(0, 1)``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
        raise ValueError(f"{type(config).__name__}: {name} must be in (0, 1), got {value!r}.")
