"""Collection of the Franka sweep world-model dataset: scripted sweeps and random actions."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, ParallelEnv
from tqdm.auto import tqdm

import anysafe_trl
from anysafe_trl._checks import require_count
from anysafe_trl.data.offline import OfflineDataset, write_offline_dataset
from anysafe_trl.envs.registration import FRANKA_SWEEP_ID, register_envs
from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig
from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.regions import TableRegion
from anysafe_trl.tasks.franka_sweep.sweeper import sweep_action

__all__ = [
    "SWEEP_GOAL_AREA",
    "collect_franka_sweep_dataset",
    "merge_franka_sweep_shards",
    "random_region",
    "render_constraint_scenes",
    "SweepEpisodeScript",
    "simulate_sweep_episode",
]

SWEEP_GOAL_AREA = TableRegion(0.35, 0.7, -0.28, 0.28)
"""Where scripted episodes draw the point they sweep objects toward."""


def random_region(
    rng: np.random.Generator, size: float, area: TableRegion = SWEEP_GOAL_AREA
) -> TableRegion:
    """A ``size`` square whose centre is uniform in ``area``, and that lies inside it.

    Examples:
        >>> import numpy as np
        >>> region = random_region(np.random.default_rng(0), 0.14)
        >>> inside = bool(SWEEP_GOAL_AREA.contains(region.centre))
        >>> round(float(region.x_max - region.x_min), 2), inside
        (0.14, True)
    """
    half = size / 2
    if 2 * half >= min(area.x_max - area.x_min, area.y_max - area.y_min):
        raise ValueError(f"random_region: a {size} m square does not fit in {area}.")
    low, high = (area.x_min + half, area.y_min + half), (area.x_max - half, area.y_max - half)
    x, y = rng.uniform(low, high)
    return TableRegion(float(x - half), float(x + half), float(y - half), float(y + half))


def render_constraint_scenes(
    count: int,
    config: FrankaSweepConfig | None = None,
    *,
    region_size: float = 0.14,
    area: TableRegion = SWEEP_GOAL_AREA,
    seed: int = 0,
    progress: bool = True,
) -> TensorDict:
    """Constraint images of the runtime kind: every object packed into a random region.

    Each scene is a fresh reset (brush and objects where the env's reset puts them), a random
    ``region_size`` square in ``area`` ([`random_region`][]), and
    [`constraint_observation`][anysafe_trl.tasks.franka_sweep.FrankaSweepEnv.constraint_observation]
    of that region: what a user shows to say "no object in there". World-model data seldom holds
    such arrangements, so these rows let a projector, a constraint bank and a calibration see the
    constraints the filter will be given.

    Args:
        count: scenes to render.
        config: env settings (image size, object count, areas).
        region_size: side of each square region, in metres.
        area: where region centres are drawn.
        seed: seed of resets, regions and placements.
        progress: show a tqdm bar.

    Returns:
        ``[count]`` rows: ``"pixels"`` (``uint8 [3, H, W]``), ``"proprio"``,
        ``"object_positions"``, ``"object_pixels"`` (of the packed objects), ``"region"``
        (``(x_min, x_max, y_min, y_max)``) and ``"episode"`` (one per scene).

    Examples:
        >>> scenes = render_constraint_scenes(2, seed=0, progress=False)
        >>> scenes["pixels"].shape, scenes["region"].shape
        (torch.Size([2, 3, 64, 64]), torch.Size([2, 4]))
        >>> bool((scenes["object_positions"][:, :, 0] >= scenes["region"][:, :1]).all())
        True
    """
    if count < 1:
        raise ValueError(f"render_constraint_scenes: count must be >= 1, got {count}.")
    config = config if config is not None else FrankaSweepConfig()
    rng = np.random.default_rng(seed)
    env = FrankaSweepEnv(dataclasses.replace(config, pixels=False))
    rows = []
    try:
        for _ in tqdm(range(count), desc="constraint scenes", disable=not progress):
            env.reset(seed=int(rng.integers(2**31)))
            region = random_region(rng, region_size, area)
            obs = env.constraint_observation(region, seed=int(rng.integers(2**31)))
            obs["region"] = np.array([region.x_min, region.x_max, region.y_min, region.y_max])
            rows.append(obs)
    finally:
        env.close()
    scenes = _stacked_observations(rows)
    scenes["region"] = torch.from_numpy(np.stack([row["region"] for row in rows])).float()
    scenes["episode"] = torch.arange(count)
    return scenes


def _stacked_observations(observations: list[dict[str, np.ndarray]]) -> TensorDict:
    """Observations of the env, stacked, with channels-first ``"pixels"``."""

    def stacked(key: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([o[key] for o in observations]))

    return TensorDict(
        pixels=stacked("pixels").permute(0, 3, 1, 2).contiguous(),
        proprio=stacked("proprio"),
        object_positions=stacked("object_positions"),
        object_pixels=stacked("object_pixels"),
        batch_size=[len(observations)],
    )


class SweepEpisodeScript:
    """The actions of one dataset episode: a noisy scripted sweep or drifting random actions.

    Scripted episodes follow [`sweep_toward`][anysafe_trl.tasks.franka_sweep.sweep_toward] toward a
    goal drawn in `SWEEP_GOAL_AREA`, with Gaussian noise ``noise_std`` on every action (a
    teleoperator's imprecision). Random episodes draw ``a_t ~ N(m, random_std^2)``, with a drift
    ``m ~ U[-0.5, 0.5]^3`` per episode so the brush travels instead of dithering in place.
    Actions are clipped to ``[-1, 1]``. Every draw comes from ``rng``, in a fixed order: the
    reset seed, the goal, the drift, then one action per step.

    Args:
        rng: source of the reset seed, the goal and the actions.
        scripted: scripted sweep or random actions.
        step_size: the env's ``step_size`` (the sweeper's gains).
        noise_std: action noise of scripted episodes.
        random_std: standard deviation of random actions.

    Examples:
        >>> import numpy as np
        >>> script = SweepEpisodeScript(np.random.default_rng(0), scripted=False)
        >>> obs = {"proprio": np.zeros(3), "object_positions": np.zeros((4, 2))}
        >>> action = script.action(obs)
        >>> action.shape, bool(np.abs(action).max() <= 1.0)
        ((3,), True)
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        scripted: bool,
        step_size: tuple[float, float, float] = (0.02, 0.02, 0.1),
        noise_std: float = 0.3,
        random_std: float = 0.6,
    ) -> None:
        self.rng = rng
        self.scripted = scripted
        self.step_size = step_size
        self.noise_std = noise_std
        self.random_std = random_std
        self.reset_seed = int(rng.integers(2**31))
        self.goal = SWEEP_GOAL_AREA.sample(rng, 1)[0]
        self.drift = rng.uniform(-0.5, 0.5, 3)

    def action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The next action, from the env's observation (``"proprio"``, ``"object_positions"``)."""
        if self.scripted:
            action = sweep_action(observation, self.goal, self.step_size)
            action = action + self.noise_std * self.rng.standard_normal(3)
        else:
            action = self.drift + self.random_std * self.rng.standard_normal(3)
        return np.clip(action, -1.0, 1.0)


def simulate_sweep_episode(
    env: FrankaSweepEnv,
    steps: int,
    *,
    scripted: bool,
    rng: np.random.Generator,
    noise_std: float = 0.3,
    random_std: float = 0.6,
) -> TensorDict:
    """One episode of the dataset, on one env: the actions of a [`SweepEpisodeScript`][].

    The episode ends early if an object falls off the table.

    Args:
        env: the env (its config decides image size and object count).
        steps: actions per episode.
        scripted: scripted sweep or random actions.
        rng: source of the reset, the goal and the actions.
        noise_std: action noise of scripted episodes.
        random_std: standard deviation of random actions.

    Returns:
        One row per observation (``steps + 1`` unless terminated early): ``"pixels"``
        (``uint8 [3, H, W]``), ``"proprio"``, ``"object_positions"``, ``"object_pixels"``,
        ``"prev_action"`` (zeros on the first row), ``"is_init"``, ``"terminated"``,
        ``"truncated"``, ``"scripted"`` and ``"step"``.
    """
    script = SweepEpisodeScript(
        rng,
        scripted=scripted,
        step_size=env.config.step_size,
        noise_std=noise_std,
        random_std=random_std,
    )
    obs, _ = env.reset(seed=script.reset_seed)
    observations, actions, terminated = [obs], [np.zeros(3)], False
    for _ in range(steps):
        action = script.action(obs)
        obs, _, terminated, _, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        if terminated:
            break
    return _episode_rows(observations, actions, terminated, scripted)


def _episode_rows(
    observations: list[dict[str, np.ndarray]],
    actions: list[np.ndarray],
    terminated: bool,
    scripted: bool,
) -> TensorDict:
    """One episode's rows: the observations with the action that led to each."""
    length = len(observations)
    last = torch.arange(length) == length - 1
    return _stacked_observations(observations).update(
        {
            "prev_action": torch.from_numpy(np.stack(actions)).float(),
            "is_init": (torch.arange(length) == 0).unsqueeze(-1),
            "terminated": (last & terminated).unsqueeze(-1),
            "truncated": (last & (not terminated)).unsqueeze(-1),
            "scripted": torch.full((length,), scripted),
            "step": torch.arange(length),
        }
    )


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


def _play_in_process(
    config: FrankaSweepConfig,
    schedule: list[tuple[str, int, bool]],
    steps: int,
    seed: int,
    seeding: str,
    bar,
) -> list[TensorDict]:
    """Every episode of ``schedule`` on one env, from one stream or from each episode's own."""
    stream = np.random.default_rng(seed)
    env = FrankaSweepEnv(config)
    played = []
    try:
        for _, episode, scripted in schedule:
            rng = stream if seeding == "stream" else np.random.default_rng([seed, episode])
            played.append(_numbered_episode(env, steps, episode, scripted, rng))
            bar.update()
    finally:
        env.close()
    return played


def _numbered_episode(
    env: FrankaSweepEnv, steps: int, episode: int, scripted: bool, rng: np.random.Generator
) -> TensorDict:
    """One episode's rows, with its id under ``"episode"``."""
    rows = simulate_sweep_episode(env, steps, scripted=scripted, rng=rng)
    return rows.set("episode", torch.full((rows.shape[0],), episode))


def _play_seeded_episodes(
    env: FrankaSweepEnv, steps: int, seed: int, episodes: list[tuple[str, int, bool]]
) -> list[TensorDict]:
    """The rows of ``episodes`` (split, id, scripted), each from its own stream ``(seed, id)``."""
    return [
        _numbered_episode(env, steps, episode, scripted, np.random.default_rng([seed, episode]))
        for _, episode, scripted in episodes
    ]


class _SweepEpisodeWorker(GymEnv):
    """torchrl's `GymEnv` of the sweep env, which also plays whole dataset episodes where it runs.

    A `ParallelEnv` forwards a method call to every worker's env and returns their results, so
    ``parallel_env.play_share(shares, seed)`` plays ``shares[worker]`` in every worker at once,
    each episode from its own stream, and sends back the finished rows: one exchange per call
    instead of one per step. torch (the `ParallelEnv`'s ``num_sub_threads``) and Mesa's software
    renderer are kept to one thread each, so that the processes, one per core, do not contend
    for the cores.

    Args:
        config: env settings.
        steps: actions per episode.
        worker: this worker's index in the `ParallelEnv`.
        **kwargs: passed on to `GymEnv` (a `ParallelEnv` adds settings of its own).
    """

    def __init__(self, config: FrankaSweepConfig, steps: int, worker: int, **kwargs) -> None:
        register_envs()
        super().__init__(FRANKA_SWEEP_ID, config=config, max_episode_steps=steps, **kwargs)
        self.steps = steps
        self.worker = worker

    def play_share(self, shares: list[list[tuple[str, int, bool]]], seed: int) -> list[TensorDict]:
        """The rows of the episodes (split, id, scripted) in ``shares[worker]``, in order."""
        # The unwrapped env is the FrankaSweepEnv that the in-process collection steps.
        with _one_renderer_thread():
            return _play_seeded_episodes(self._env.unwrapped, self.steps, seed, shares[self.worker])


@contextlib.contextmanager
def _one_renderer_thread():
    """Mesa's software renderer on one thread, if this process first renders in this block.

    Mesa reads ``LP_NUM_THREADS`` once, when a process first renders, so the count holds for
    every later render in the process too. A value the user set is kept.
    """
    unset = "LP_NUM_THREADS" not in os.environ
    if unset:
        os.environ["LP_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        if unset:
            del os.environ["LP_NUM_THREADS"]


# Episodes a process plays per chunk: few enough to keep the progress bar moving and to share
# the last ones evenly.
_EPISODES_PER_CHUNK = 8


class _ChunkQueue:
    """Chunks of episode positions, handed to whichever process asks first, until stopped."""

    def __init__(self, chunks: list[list[int]]) -> None:
        self._chunks = iter(chunks)
        self._lock = threading.Lock()
        self._stopped = False

    def take(self) -> list[int]:
        """The next chunk; empty once every chunk is out or the queue is stopped."""
        with self._lock:
            return [] if self._stopped else next(self._chunks, [])

    def stop(self) -> None:
        """Hand out no more chunks (a process failed)."""
        with self._lock:
            self._stopped = True


def _play_in_workers(
    config: FrankaSweepConfig,
    schedule: list[tuple[str, int, bool]],
    steps: int,
    seed: int,
    workers: int,
    bar,
) -> list[TensorDict]:
    """The episodes of ``schedule``, played by this process and ``workers - 1`` others.

    The others are the workers of a `ParallelEnv` (`_SweepEpisodeWorker`), driven from a
    thread of this process. The episodes go out a chunk at a time to whichever process is
    free, so this process plays while the workers start, and the last chunks go to whichever
    finishes first. Each worker's first chunk is kept for it, so that every process plays.
    Every episode draws from its own stream, so it is the episode the in-process collection
    plays wherever it runs.
    """
    size = min(_EPISODES_PER_CHUNK, -(-len(schedule) // workers))
    chunks = [list(range(k, min(k + size, len(schedule)))) for k in range(0, len(schedule), size)]
    kept = chunks[1:workers] + [[]] * (workers - len(chunks))
    queue = _ChunkQueue(chunks[:1] + chunks[workers:])
    played: list[TensorDict | None] = [None] * len(schedule)
    recording = threading.Lock()

    def record(positions: list[int], rows: list[TensorDict]) -> None:
        with recording:
            for position, episode_rows in zip(positions, rows, strict=True):
                played[position] = episode_rows
            bar.update(len(positions))

    def drive_workers() -> None:
        try:
            env = ParallelEnv(
                workers - 1,
                functools.partial(_SweepEpisodeWorker, config, steps),
                create_env_kwargs=[{"worker": i} for i in range(workers - 1)],
                use_buffers=False,
                metadata_from_workers=True,  # starts the workers; builds no env in this process
            )
            try:
                shares = kept
                while any(shares):
                    rows = env.play_share([[schedule[k] for k in share] for share in shares], seed)
                    for share, share_rows in zip(shares, rows, strict=True):
                        record(share, share_rows)
                    shares = [queue.take() for _ in shares]
            finally:
                env.close()
        except BaseException:
            queue.stop()
            raise

    with ThreadPoolExecutor(max_workers=1) as pool, _one_renderer_thread():
        others = pool.submit(drive_workers)
        env = FrankaSweepEnv(config)
        try:
            while chunk := queue.take():
                record(chunk, _play_seeded_episodes(env, steps, seed, [schedule[k] for k in chunk]))
        except BaseException:
            queue.stop()
            raise
        finally:
            env.close()
        others.result()
    return played
