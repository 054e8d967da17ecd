"""The Franka sweep's world-model dataset: collection in shards, and merging them."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Literal

import torch
from tqdm.auto import tqdm

import anysafe_trl
from anysafe_trl._checks import require_count
from anysafe_trl.data.offline import OfflineDataset, write_offline_dataset
from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig
from anysafe_trl.tasks.franka_sweep.workers import _play_in_process, _play_in_workers

__all__ = ["collect_franka_sweep_dataset", "merge_franka_sweep_shards"]


"""Where scripted episodes draw the point they sweep objects toward."""


def collect_franka_sweep_dataset(
    path: str | os.PathLike,
    episodes: Mapping[str, int],
    config: FrankaSweepConfig | None = None,
    *,
    steps: int = 40,
    scripted_fraction: float = 0.25,
    seed: int = 0,
    seeding: Literal["stream", "per_episode"] = "stream",
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
) -> OfflineDataset:
    """Collect the Franka sweep world-model dataset and write it to disk.

    Each split mixes scripted sweeps and random-action episodes ([`SweepEpisodeScript`][]) in
    the proportion ``scripted_fraction`` (the paper's 300 teleoperated and 1000 random
    trajectories: 0.23), interleaved so every prefix of a split has the same mix. Splits get
    disjoint episode ids in the order given.

    ``seeding="stream"`` plays the episodes one after the other on one env, all drawing from
    one random stream seeded by ``seed``. With ``seeding="per_episode"`` episode ``k`` draws
    from its own stream, seeded by ``(seed, k)``, so any process can play any episode:
    ``workers=N`` shares them, a chunk of episodes at a time, between this process and the
    ``N - 1`` workers of a torchrl `ParallelEnv`, which play whole episodes and send back their
    rows, and every ``N`` writes the same dataset (another one than the single stream's; the
    metadata records ``"seeding": "per_episode"``). ``shard=(i, M)`` collects only every
    ``M``-th episode of each split, from its ``i``-th on, so that ``M`` machines can share a
    collection; [`merge_franka_sweep_shards`][] joins the ``M`` shards into the dataset one
    machine would have written.

    Args:
        path: destination folder (must not exist); written atomically.
        episodes: number of episodes per split, e.g. ``{"train": 400, "test": 40}``.
        config: env settings; defaults to [`FrankaSweepConfig`][].
        steps: actions per episode.
        scripted_fraction: share of scripted episodes, in ``[0, 1]``.
        seed: seed of the whole collection.
        seeding: ``"stream"`` or ``"per_episode"`` (see above).
        workers: processes that play episodes at once, this one included; more than one
            needs ``seeding="per_episode"``. One plays them all in this process.
        shard: ``(index, count)``: collect this share of every split (see above); needs
            ``seeding="per_episode"`` and at least ``count`` episodes per split. ``None``
            collects every episode.
        progress: show a tqdm bar.

    Returns:
        The dataset, opened from disk.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp() + "/sweep"
        >>> data = collect_franka_sweep_dataset(folder, {"train": 2, "test": 1}, steps=3,
        ...                                     progress=False)
        >>> data["train"]["pixels"].shape, data["train"]["object_pixels"].shape
        (torch.Size([8, 3, 64, 64]), torch.Size([8, 4, 2]))
    """
    config = config if config is not None else FrankaSweepConfig()
    if not config.pixels:
        raise ValueError("collect_franka_sweep_dataset: the env config must render pixels.")
    if not 0.0 <= scripted_fraction <= 1.0:
        raise ValueError(
            f"collect_franka_sweep_dataset: scripted_fraction must be in [0, 1], "
            f"got {scripted_fraction}."
        )
    if steps < 1:
        raise ValueError(f"collect_franka_sweep_dataset: steps must be >= 1, got {steps}.")
    if seeding not in ("stream", "per_episode"):
        raise ValueError(
            f"collect_franka_sweep_dataset: seeding must be 'stream' or 'per_episode', "
            f"got {seeding!r}."
        )
    require_count(workers, "workers", "collect_franka_sweep_dataset")
    if workers > 1 and seeding == "stream":
        raise ValueError(
            f"collect_franka_sweep_dataset: workers={workers} needs seeding='per_episode': "
            "episodes of one random stream can only be played one after the other."
        )
    if not episodes:
        raise ValueError("collect_franka_sweep_dataset: episodes must name at least one split.")
    for name, count in episodes.items():
        if not isinstance(count, int) or count < 1:
            raise ValueError(
                f"collect_franka_sweep_dataset: split {name!r} needs >= 1 episodes, got {count!r}."
            )
    shard_index, shard_count = _checked_shard(shard, seeding, episodes)
    schedule, first = [], 0
    for name, count in episodes.items():
        # Interleaved: the k-th episode is scripted when the running share falls short.
        schedule += [
            (
                name,
                first + index,
                int((index + 1) * scripted_fraction) > int(index * scripted_fraction),
            )
            for index in range(shard_index, count, shard_count)
        ]
        first += count
    bar = tqdm(total=len(schedule), desc="sweep episodes", unit="ep", disable=not progress)
    try:
        if workers == 1:
            played = _play_in_process(config, schedule, steps, seed, seeding, bar)
        else:
            played = _play_in_workers(config, schedule, steps, seed, workers, bar)
    finally:
        bar.close()
    splits = {
        name: torch.cat(
            [rows for (split, _, _), rows in zip(schedule, played, strict=True) if split == name]
        )
        for name in episodes
    }
    metadata = {
        "generator": "collect_franka_sweep_dataset",
        "library_version": anysafe_trl.__version__,
        "config": asdict(config),
        "episodes_per_split": dict(episodes),
        "steps": steps,
        "scripted_fraction": scripted_fraction,
        "seed": seed,
    }
    if seeding == "per_episode":  # datasets of one stream predate the key
        metadata["seeding"] = seeding
    if shard is not None:
        metadata["shard"] = [shard_index, shard_count]
    return write_offline_dataset(path, splits, metadata)


def _checked_shard(
    shard: tuple[int, int] | None, seeding: str, episodes: Mapping[str, int]
) -> tuple[int, int]:
    """``(index, count)`` of a valid shard; ``(0, 1)`` for the whole collection."""
    if shard is None:
        return 0, 1
    try:
        index, count = shard
    except (TypeError, ValueError):
        index = count = None
    if not all(isinstance(n, int) and not isinstance(n, bool) for n in (index, count)) or not (
        0 <= index < count
    ):
        raise ValueError(
            "collect_franka_sweep_dataset: shard must be (index, count) with "
            f"0 <= index < count, got {shard!r}."
        )
    if seeding != "per_episode":
        raise ValueError(
            "collect_franka_sweep_dataset: a shard needs seeding='per_episode': episodes of one "
            "random stream cannot be played apart from the others."
        )
    short = {name: n for name, n in episodes.items() if n < count}
    if short:
        raise ValueError(
            f"collect_franka_sweep_dataset: {count} shards need >= {count} episodes per split; "
            f"{short} have fewer."
        )
    return index, count


def merge_franka_sweep_shards(
    shards: Sequence[str | os.PathLike], path: str | os.PathLike
) -> OfflineDataset:
    """Join the shards of one collection into the dataset that one machine would have written.

    Every shard must come from the same call of [`collect_franka_sweep_dataset`][] but for its
    ``shard=(i, M)``, and the ``M`` shards must all be there, once each. Each is checked
    against its digests as it is opened. The rows of each split are read into memory and put
    back in episode order, so the merged dataset, its metadata and its fingerprint are those of
    the collection without shards.

    Args:
        shards: the shard folders, in any order.
        path: destination folder (must not exist); written atomically.

    Returns:
        The merged dataset, opened from disk.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> shards = [
        ...     collect_franka_sweep_dataset(f"{folder}/shard{i}", {"train": 2}, steps=2,
        ...                                  seeding="per_episode", shard=(i, 2), progress=False)
        ...     for i in range(2)]
        >>> whole = merge_franka_sweep_shards([s.path for s in shards], f"{folder}/whole")
        >>> whole.episode_ids("train"), "shard" in whole.metadata
        ([0, 1], False)
    """
    if not shards:
        raise ValueError("merge_franka_sweep_shards: no shards given.")
    datasets = [OfflineDataset.load(folder) for folder in shards]
    for data in datasets:
        if data.metadata.get("generator") != "collect_franka_sweep_dataset" or (
            "shard" not in data.metadata
        ):
            raise ValueError(
                f"merge_franka_sweep_shards: {data.path} is not a shard of a Franka sweep "
                "collection (collect_franka_sweep_dataset(..., shard=(i, M)))."
            )
    first = datasets[0]
    collection = _collection_metadata(first)
    for data in datasets[1:]:
        own = _collection_metadata(data)
        if own != collection:
            differ = sorted(
                k for k in own.keys() | collection.keys() if own.get(k) != collection.get(k)
            )
            raise ValueError(
                f"merge_franka_sweep_shards: {data.path} is a shard of another collection than "
                f"{first.path} (they differ in {differ})."
            )
    count = first.metadata["shard"][1]
    by_index = {}
    for data in datasets:
        index, own_count = data.metadata["shard"]
        if own_count != count:
            raise ValueError(
                f"merge_franka_sweep_shards: {data.path} is one of {own_count} shards, "
                f"{first.path} one of {count}."
            )
        if index in by_index:
            raise ValueError(
                f"merge_franka_sweep_shards: {data.path} and {by_index[index].path} are both "
                f"shard {index}."
            )
        by_index[index] = data
    missing = sorted(set(range(count)) - set(by_index))
    if missing:
        raise ValueError(
            f"merge_franka_sweep_shards: the collection has {count} shards; {missing} missing."
        )
    splits = {}
    for name in datasets[0].split_names:
        rows = torch.cat([data[name].to_tensordict() for data in datasets])
        splits[name] = rows[torch.argsort(rows["episode"], stable=True)]
    return write_offline_dataset(path, splits, collection)


def _collection_metadata(shard: OfflineDataset) -> dict:
    """A shard's metadata without what is its own: its index, its splits' rows and digests."""
    own = {"format", "splits", "metadata_sha256", "shard"}
    return {key: value for key, value in shard.metadata.items() if key not in own}
