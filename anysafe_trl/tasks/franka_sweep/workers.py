"""Playing many sweep episodes at once: worker processes, one renderer thread each."""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, ParallelEnv

from anysafe_trl.envs.registration import FRANKA_SWEEP_ID, register_envs
from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig
from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.episodes import simulate_sweep_episode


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
