"""Names that moved into a task package stay importable from where they were documented."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from typing import Any


def moved_to(package: str, target: str, names: Iterable[str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` that finds ``names`` in ``target`` on first use.

    The old package does not import the task at import time, so imports keep going one way
    (generic parts never load a task) while ``from anysafe_trl.envs import DubinsCarEnv`` works.

    Args:
        package: the old package's name, for the error of an unknown attribute.
        target: the module the names live in now.
        names: the names that moved.
    """
    moved = frozenset(names)

    def __getattr__(name: str) -> Any:
        if name in moved:
            return getattr(importlib.import_module(target), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
