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
