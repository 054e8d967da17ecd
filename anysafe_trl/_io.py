"""Atomic writes: a file or folder appears under its name only once it is complete."""

from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | os.PathLike, *, directory: bool = False) -> Iterator[Path]:
    """Yield a staging path beside ``path`` and rename it to ``path`` when the block succeeds.

    The staging file or folder gets the usual permissions (``0o666`` or ``0o777`` less the
    umask) and is synced to disk before the rename; on any exception it is removed and ``path``
    is left as it was.

    Args:
        path: the final file or folder.
        directory: stage a folder instead of a file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if directory:
        staging = Path(tempfile.mkdtemp(prefix=staging_prefix(path.name), dir=path.parent))
    else:
        handle, name = tempfile.mkstemp(prefix=staging_prefix(path.name), dir=path.parent)
        os.close(handle)
        staging = Path(name)
    try:
        yield staging
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, (0o777 if directory else 0o666) & ~umask)
        for item in staging.rglob("*") if directory else [staging]:
            if item.is_file():
                _fsync(item)
        os.replace(staging, path)
        _fsync(path.parent)
    except BaseException:
        if directory:
            shutil.rmtree(staging, ignore_errors=True)
        else:
            staging.unlink(missing_ok=True)
        raise


# What only this library stages under: the prefix, the final name, "." and tempfile's 8 random
# characters; a user's own hidden files in a run folder never match it.
STAGING_PREFIX = ".anysafe-staging."
_STAGING_NAME = re.compile(rf"^{re.escape(STAGING_PREFIX)}.+\.[a-z0-9_]{{8}}$")


def staging_prefix(name: str) -> str:
    """The prefix of a staging file or folder for ``name``, which `remove_staging` removes.

    Examples:
        >>> staging_prefix("world_model.pt")
        '.anysafe-staging.world_model.pt.'
    """
    return f"{STAGING_PREFIX}{name}."


def remove_staging(folder: str | os.PathLike) -> list[Path]:
    """Remove what interrupted [`atomic_path`][] writes left anywhere under ``folder``.

    Only call it while no other process writes there (a recipe holds its run folder's lock).

    Returns:
        The removed paths.
    """
    removed = []
    for entry in sorted(Path(folder).rglob(".*")):
        if _STAGING_NAME.match(entry.name) and entry.exists():
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


def _fsync(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def require_free_space(path: str | os.PathLike, needed: int, spare: int, what: str) -> None:
    """Raise ENOSPC unless the disk that will hold ``path`` has ``needed + spare`` bytes free.

    Args:
        path: the file or folder about to be written (its nearest existing parent is asked).
        needed: the bytes the write adds.
        spare: the bytes kept free beside them (metadata, file system overhead, other writers).
        what: the write, for the message (``"the checkpoint world_model.pt"``).

    Raises:
        OSError: with ``errno.ENOSPC`` and a message that gives both amounts and what is free.

    Examples:
        >>> require_free_space("/tmp/x.pt", 1, 0, "a test")
        >>> require_free_space("/tmp/x.pt", 1 << 62, 0, "a test")
        Traceback (most recent call last):
        ...
        OSError: [Errno 28] writing a test needs 4611686018427 MB (and 0 MB to spare), ...
    """
    parent = next(folder for folder in Path(path).absolute().parents if folder.exists())
    free = shutil.disk_usage(parent).free
    if needed + spare > free:
        raise OSError(
            errno.ENOSPC,
            f"writing {what} needs {needed / 1e6:.0f} MB (and {spare / 1e6:.0f} MB to spare), "
            f"but {parent} has only {free / 1e6:.0f} MB free",
        )
