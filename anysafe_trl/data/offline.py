"""Offline trajectory datasets stored as memory-mapped TensorDicts, one folder per split."""

from __future__ import annotations

import errno
import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer, SliceSampler, TensorStorage

from anysafe_trl._io import atomic_path, require_free_space

__all__ = ["DatasetError", "OfflineDataset", "window_replay_buffer", "write_offline_dataset"]

FORMAT = "anysafe_trl.offline/2"
# Datasets of this format were written without digests of their files.
_FORMAT_WITHOUT_DIGESTS = "anysafe_trl.offline/1"
METADATA_FILE = "metadata.json"


class DatasetError(RuntimeError):
    """A dataset folder is missing, incomplete, corrupt or not the one that was asked for."""


class OfflineDataset:
    """Episodes of observations on disk, split by episode into disjoint named splits.

    Each split is a memory-mapped `TensorDict` with one row per
    observation; rows of an episode are contiguous and share an ``"episode"`` id. Nothing
    is read into memory until it is indexed. Use [`load`][] to open a folder written by
    [`write_offline_dataset`][] (for example by
    [`collect_dubins_dataset`][anysafe_trl.tasks.dubins.collect_dubins_dataset]).

    Args:
        path: the dataset folder.
        metadata: the parsed ``metadata.json``.
        splits: the memory-mapped split tensordicts.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(episode=torch.tensor([0, 0, 0, 1, 1, 1]), obs=torch.arange(6.0),
        ...                   batch_size=[6])
        >>> folder = tempfile.mkdtemp() + "/toy"
        >>> dataset = write_offline_dataset(folder, {"train": rows}, {"env": "toy"})
        >>> OfflineDataset.load(folder)["train"]["obs"].tolist()
        [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        >>> buffer = dataset.replay_buffer("train", batch_size=2, slice_len=3)
        >>> buffer.sample()["episode"].shape  # two windows of three steps, each in one episode
        torch.Size([2, 3])
    """

    def __init__(self, path: Path, metadata: dict[str, Any], splits: dict[str, TensorDictBase]):
        self.path = path
        self.metadata = metadata
        self._splits = splits

    @property
    def fingerprint(self) -> str:
        """A hash of the metadata: two datasets with the same fingerprint hold the same data."""
        canonical = json.dumps(self.metadata, sort_keys=True).encode()
        return hashlib.sha1(canonical).hexdigest()[:16]

    @property
    def split_names(self) -> list[str]:
        """Names of the splits, in the order they were written."""
        return list(self._splits)

    def __getitem__(self, split: str) -> TensorDictBase:
        if split not in self._splits:
            raise KeyError(
                f"Dataset {self.path} has no split {split!r}; it has {self.split_names}."
            )
        return self._splits[split]

    def episode_ids(self, split: str) -> list[int]:
        """The episode ids of a split, as recorded in the metadata."""
        self[split]  # an unknown split raises a KeyError that lists the known ones
        return list(self.metadata["splits"][split]["episodes"])

    def replay_buffer(
        self,
        split: str,
        *,
        batch_size: int,
        slice_len: int,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> ReplayBuffer:
        """A replay buffer of ``[batch_size, slice_len]`` windows inside the episodes of a split.

        See [`window_replay_buffer`][] for the arguments.

        Raises:
            DatasetError: the split has no episode of ``slice_len`` rows.
        """
        try:
            return window_replay_buffer(
                self[split],
                batch_size=batch_size,
                slice_len=slice_len,
                device=device,
                generator=generator,
            )
        except ValueError as err:
            raise DatasetError(f"Split {split!r} of dataset {self.path}: {err}") from None

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        *,
        expect: Mapping[str, Any] | None = None,
        verify: bool = True,
    ) -> OfflineDataset:
        """Open a dataset folder, checking that it is complete, consistent and unchanged.

        The metadata carries a SHA-256 of itself and of every split file, taken when the
        dataset was written. The metadata's own digest and the file sizes are always checked;
        ``verify`` also hashes every file (about 1 GB/s per core, on two threads).

        Args:
            path: the dataset folder.
            expect: metadata entries the caller relies on (for example
                ``{"env_params": {...}}``); any difference raises [`DatasetError`][].
            verify: check each file's contents against its digest.

        Returns:
            The dataset, with each split memory-mapped.

        Raises:
            DatasetError: the folder or its metadata is missing or changed, a split is
                missing, truncated, changed (``verify``) or has a different number of rows than
                recorded, the dataset was written without digests, or ``expect`` differs.
        """
        path = Path(path)
        meta_file = path / METADATA_FILE
        if not meta_file.is_file():
            what = "does not exist" if not path.exists() else f"has no {METADATA_FILE}"
            raise DatasetError(f"Dataset folder {path} {what}: it is not a complete dataset.")
        try:
            metadata = json.loads(meta_file.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"Dataset metadata {meta_file} is not valid JSON: {err}.") from err
        if metadata.get("format") == _FORMAT_WITHOUT_DIGESTS:
            raise DatasetError(
                f"Dataset {path} was written by an older version of anysafe_trl, with no digests "
                "to check its files against; collect it again (a recipe: run with --redo)."
            )
        if metadata.get("format") != FORMAT:
            raise DatasetError(
                f"Dataset {path} has format {metadata.get('format')!r}; expected {FORMAT!r}."
            )
        if metadata.get("metadata_sha256") != _metadata_digest(metadata):
            raise DatasetError(
                f"Dataset metadata {meta_file} has changed since it was written (its digest "
                "does not match); collect the dataset again."
            )
        for key, wanted in (expect or {}).items():
            found = metadata.get(key)
            if found != wanted:
                raise DatasetError(
                    f"Dataset {path} does not match what was asked for: {key} is {found!r}, "
                    f"expected {wanted!r}. Collect it again or point to another folder."
                )
        splits = {}
        for name, info in _split_records(metadata, meta_file).items():
            split_dir = path / name
            if not split_dir.is_dir():
                raise DatasetError(f"Dataset {path} is missing the folder of split {name!r}.")
            # Checked before mapping: tensordict silently zero-extends a short file on load.
            _check_file_sizes(split_dir, info["files"], name)
            if verify:
                _check_file_digests(split_dir, info["files"], name)
            try:
                data = TensorDict.load_memmap(split_dir)
            except Exception as err:
                raise DatasetError(
                    f"Split {name!r} of dataset {path} cannot be read (truncated or corrupt): {err}"
                ) from err
            if data.batch_size != torch.Size([info["rows"]]):
                raise DatasetError(
                    f"Split {name!r} of dataset {path} has {tuple(data.batch_size)} rows; "
                    f"the metadata records {info['rows']}."
                )
            splits[name] = data
        return cls(path, metadata, splits)


def window_replay_buffer(
    rows: TensorDictBase,
    *,
    batch_size: int,
    slice_len: int,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> ReplayBuffer:
    """A replay buffer over episode rows that samples ``[batch_size, slice_len]`` windows.

    Windows come from torchrl's `SliceSampler` keyed on ``"episode"``
    (rows of an episode must be contiguous), so no window crosses an episode boundary;
    episodes shorter than ``slice_len`` are never sampled.

    Args:
        rows: one row per observation, with an ``"episode"`` entry; memory-mapped or not.
        batch_size: number of windows per sample.
        slice_len: number of consecutive rows per window.
        device: device the sampled batch is moved to.
        generator: random generator of the sampler, for reproducible windows that leave the
            global generator alone; the global one when ``None``.

    Returns:
        A `ReplayBuffer` whose ``sample()`` returns a tensordict of shape
        ``[batch_size, slice_len]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(episode=torch.tensor([0, 0, 0, 1, 1]), batch_size=[5])
        >>> window_replay_buffer(rows, batch_size=4, slice_len=2).sample().shape
        torch.Size([4, 2])
    """
    if batch_size < 1 or slice_len < 1:
        raise ValueError(
            f"batch_size and slice_len must be >= 1, got {batch_size} and {slice_len}."
        )
    lengths = torch.unique_consecutive(rows["episode"], return_counts=True)[1]
    if int(lengths.max()) < slice_len:
        raise ValueError(f"no episode has {slice_len} rows (the longest has {int(lengths.max())}).")

    def to_windows(batch: TensorDictBase) -> TensorDictBase:
        batch = batch.reshape(batch_size, slice_len)
        return batch if device is None else batch.to(device)

    return ReplayBuffer(
        storage=TensorStorage(rows),
        sampler=SliceSampler(slice_len=slice_len, traj_key="episode", cache_values=True),
        batch_size=batch_size * slice_len,
        transform=to_windows,
        generator=generator,
    )


def write_offline_dataset(
    path: str | os.PathLike,
    splits: Mapping[str, TensorDictBase],
    metadata: Mapping[str, Any],
    *,
    placeholders: Sequence[str] = (),
    fill: Callable[[str, TensorDictBase], None] | None = None,
) -> OfflineDataset:
    """Write splits and metadata to ``path`` atomically.

    Everything is written into a temporary sibling folder that is renamed to ``path`` only
    when complete, so an interrupted write never leaves a folder that [`OfflineDataset.load`][]
    accepts. The disk space of every file is reserved before any byte is written, so a disk
    that fills up midway raises [`DatasetError`][] instead of killing the process (a
    memory-mapped write to a full disk is a ``SIGBUS``). Each file's SHA-256 is stored in the
    metadata, and the metadata's own.

    Args:
        path: destination folder; it must not exist yet.
        splits: one tensordict per split, with one row per observation and an ``"episode"``
            entry.
        metadata: JSON-serialisable description stored in ``metadata.json``; ``format`` and the
            per-split ``episodes`` and ``rows`` are added.
        placeholders: keys whose entries only give shape and dtype (an ``expand``-ed zero,
            say): their files are allocated but written by ``fill``, not copied.
        fill: ``fill(name, memmapped_split)``, called once each split's files exist, to write
            the placeholders in chunks (for example rendered pixels); required with
            placeholders.

    Returns:
        The written dataset, opened with [`OfflineDataset.load`][].

    Raises:
        DatasetError: the disk cannot hold the dataset (checked before the write starts, and
            again when each split's space is reserved).
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(
            f"Dataset folder {path} already exists; remove it to write a new one."
        )
    if placeholders and fill is None:
        raise ValueError(f"write_offline_dataset: placeholders {list(placeholders)} need a fill.")
    _check_free_space(path, splits)
    with atomic_path(path, directory=True) as staging:
        split_info = {}
        for name, data in splits.items():
            if "episode" not in data.keys():
                raise KeyError(f'write_offline_dataset: split {name!r} has no "episode" entry.')
            if data.batch_dims != 1:
                raise ValueError(
                    f"write_offline_dataset: split {name!r} must have one batch dimension, "
                    f"got batch size {tuple(data.batch_size)}."
                )
            # memmap_like only sizes its files (sparse) and writes their small JSON metadata:
            # no data byte lands on disk before its blocks are reserved
            stored = data.memmap_like(staging / name)
            _reserve_space(staging / name, path)
            stored.update_(data.exclude(*placeholders))
            if fill is not None:
                fill(name, stored)
            split_info[name] = {
                "rows": data.batch_size[0],
                "episodes": torch.unique_consecutive(data["episode"]).tolist(),
                "files": _file_records(staging / name),
            }
        full = dict(metadata, format=FORMAT, splits=split_info)
        full["metadata_sha256"] = _metadata_digest(full)
        (staging / METADATA_FILE).write_text(json.dumps(full, indent=2))
    return OfflineDataset.load(path, verify=False)  # the digests were just taken


def _split_records(metadata: Mapping[str, Any], meta_file: Path) -> dict[str, dict[str, Any]]:
    """The per-split records of the metadata, checked for the fields [`load`][] reads."""
    records = metadata.get("splits")
    if not isinstance(records, dict) or not records:
        raise DatasetError(f"Dataset metadata {meta_file} records no splits.")
    for name, record in records.items():
        missing = {"rows", "episodes", "files"} - set(record)
        if missing:
            raise DatasetError(
                f"Dataset metadata {meta_file} lacks {sorted(missing)} for split {name!r}; "
                "it was written by another version: collect the dataset again."
            )
    return records


def _check_free_space(path: Path, splits: Mapping[str, TensorDictBase]) -> None:
    """Refuse a write the disk cannot hold: a memory-mapped write to a full disk is a SIGBUS."""
    needed = sum(
        tensor.numel() * tensor.element_size()
        for data in splits.values()
        for tensor in data.values(include_nested=True, leaves_only=True)
    )
    try:
        require_free_space(path, needed, _FREE_SPACE_MARGIN, f"the dataset {path}")
    except OSError as err:
        raise DatasetError(f"{err.strerror}; free some space or write elsewhere.") from None


# Kept free beside the dataset's own bytes (metadata, file system overhead).
_FREE_SPACE_MARGIN = 64 * 2**20


def _reserve_space(folder: Path, path: Path) -> None:
    """Allocate the blocks of every file under ``folder``, so that writing them cannot fail."""
    for item in _split_files(folder):
        descriptor = os.open(item, os.O_RDWR)
        try:
            os.posix_fallocate(descriptor, 0, item.stat().st_size)
        except OSError as err:
            if err.errno != errno.ENOSPC:
                raise
            raise DatasetError(
                f"The disk filled up while writing the dataset {path}: no room for "
                f"{item.name} ({item.stat().st_size / 1e9:.2f} GB); nothing was kept. Free "
                "some space or write elsewhere."
            ) from err
        finally:
            os.close(descriptor)


def _metadata_digest(metadata: Mapping[str, Any]) -> str:
    """SHA-256 of the metadata without its own digest, in a canonical form."""
    content = {key: value for key, value in metadata.items() if key != "metadata_sha256"}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _file_digest(path: Path) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            sha.update(block)  # hashlib releases the GIL: files hash in parallel threads
    return sha.hexdigest()


def _split_files(folder: Path) -> list[Path]:
    """Every file under a split folder (nested entries are stored in subfolders)."""
    return [item for item in sorted(folder.rglob("*")) if item.is_file()]


def _relative(item: Path, folder: Path) -> str:
    return item.relative_to(folder).as_posix()


def _digests(files: Sequence[Path]) -> list[str]:
    with ThreadPoolExecutor(max(1, min(len(files), os.cpu_count() or 1))) as pool:
        return list(pool.map(_file_digest, files))


def _file_records(folder: Path) -> dict[str, dict[str, Any]]:
    """Size and SHA-256 of each file of a split folder."""
    files = _split_files(folder)
    return {
        _relative(item, folder): {"bytes": item.stat().st_size, "sha256": digest}
        for item, digest in zip(files, _digests(files), strict=True)
    }


def _check_file_sizes(folder: Path, recorded: Mapping[str, Mapping], split: str) -> None:
    """Raise if a file of a split is missing or has another size than when it was written."""
    found = {_relative(item, folder): item.stat().st_size for item in _split_files(folder)}
    for file, record in recorded.items():
        size = record["bytes"]
        if found.get(file) != size:
            state = "missing" if file not in found else f"{found[file]} bytes instead of {size}"
            raise DatasetError(
                f"Split {split!r} of dataset {folder.parent} is truncated or corrupt: "
                f"{folder / file} is {state}."
            )


def _check_file_digests(folder: Path, recorded: Mapping[str, Mapping], split: str) -> None:
    """Raise if a file of a split has changed since it was written."""
    files = [folder / file for file in recorded]
    for (file, record), digest in zip(recorded.items(), _digests(files), strict=True):
        if digest != record["sha256"]:
            raise DatasetError(
                f"Split {split!r} of dataset {folder.parent} is corrupt: {folder / file} has "
                "changed since it was written (its SHA-256 does not match the metadata's); "
                "collect the dataset again."
            )
