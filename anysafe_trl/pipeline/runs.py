"""Pieces every recipe's stages share: the run-folder lock, the device, running stages."""

from __future__ import annotations

import ctypes
import fcntl
import json
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from anysafe_trl._io import remove_staging
from anysafe_trl.allocator import reuse_freed_memory
from anysafe_trl.data import OfflineDataset
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.pipeline.provenance import (
    check_records,
    check_unchanged,
)
from anysafe_trl.threads import usable_cores, use_threads
from anysafe_trl.world_models import RSSMWorldModel

# Seconds over which a run measures the cores other processes keep busy.
THREAD_CHECK_SECONDS = 0.25

# Reach-avoid training of the smoke presets: every code path, in seconds.
SMOKE_REACH_AVOID = ReachAvoidTrainingConfig(
    updates=20,
    batch_size=32,
    frames_per_batch=64,
    updates_per_batch=10,
    random_frames=64,
    hidden=(16, 16),
    constraint_embed=8,
    gamma_anneal_updates=10,
    checkpoint_every=10,
    log_every=5,
    exact_resume=True,
)


def load_metrics(run_dir: Path) -> dict:
    """``run_dir/metrics.json``, checked against the digest the evaluate stage recorded.

    Raises:
        ArtefactChanged: the file was changed since the evaluate stage wrote it.
    """
    path = Path(run_dir) / "metrics.json"
    check_unchanged(path)
    return json.loads(path.read_text())


def training_device(device: str | None) -> torch.device:
    """``device``, or CUDA when available and ``device`` is ``None``."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class RunFolderBusy(RuntimeError):
    """Another process holds the run folder's lock."""


class RunFolderUnusable(RuntimeError):
    """The run folder is a file, or cannot be created or written."""


@contextmanager
def run_folder_lock(run_dir: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``run_dir`` (``fcntl.flock`` on ``run_dir/.lock``).

    One process at a time writes a run folder: a second one would resume the first one's
    partial checkpoints and write them too. The lock file holds the owner's PID, and the lock
    goes with the process, so a killed run leaves nothing to clean up.

    Raises:
        RunFolderBusy: another process holds the lock; the message names its PID.
        RunFolderUnusable: ``run_dir`` is a file, or cannot be created or written.
    """
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderUnusable(f"{run_dir} is a file, not a folder; pick another --run-dir.")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        handle = open(run_dir / ".lock", "a+")  # held, and locked, until the context ends
    except OSError as err:
        raise RunFolderUnusable(
            f"cannot write to the run folder {run_dir} ({err.strerror}); pick another --run-dir."
        ) from None
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            raise RunFolderBusy(
                f"{run_dir} is in use by process {holder}; wait for it to end or pick another "
                "--run-dir."
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        yield
    finally:
        handle.close()  # closing the file releases the lock


def run_stages(
    stages: Mapping[str, Callable[[Any], Path]],
    config: Any,
    check: Callable[[Any], None] | None = None,
) -> dict[str, Path]:
    """Run the stages named in ``config.stages``, in the order of ``stages``, holding the lock.

    What interrupted writes left in the run folder (staging files and folders) is removed
    first, and every record of what an artefact was made from is read. torch runs on
    ``config.threads`` threads, or as many as `choose_threads` finds free, and gets its
    previous count back after. The time of each stage is printed at the end.

    Args:
        stages: every stage of a recipe, in pipeline order.
        config: the recipe configuration (with ``stages`` and ``run_dir`` fields).
        check: called with ``config`` under the lock, before any stage (a recipe's check that
            no stage would read a stale artefact).

    Returns:
        The artefact path of each stage that ran.

    Raises:
        ValueError: a stage name is unknown.
        RunFolderBusy: another process is running in ``config.run_dir``.
        RunFolderUnusable: ``config.run_dir`` is a file or cannot be written.
        RecordUnreadable: a sidecar record in ``config.run_dir`` is corrupt.
    """
    unknown = set(config.stages) - set(stages)
    if unknown:
        raise ValueError(f"Unknown stages {sorted(unknown)}; the stages are {list(stages)}.")
    previous = torch.get_num_threads()
    with run_folder_lock(Path(config.run_dir)):
        for leftover in remove_staging(config.run_dir):
            print(f"[run] removed {leftover}, left by an interrupted write")
        check_records(config.run_dir)  # a corrupt record stops the run before any work
        if check is not None:
            check(config)
        threads = use_threads(config.threads, interval=THREAD_CHECK_SECONDS)
        print(f"[run] torch uses {threads} thread(s) of {usable_cores()} usable core(s)")
        reuse_freed_memory()
        started = time.perf_counter()
        artefacts, seconds = {}, {}
        try:
            with DiskUse(config.run_dir) as disk:
                for name, stage in stages.items():
                    if name in config.stages:
                        start = time.perf_counter()
                        artefacts[name] = stage(config)
                        seconds[name] = time.perf_counter() - start
        finally:
            torch.set_num_threads(previous)
        timings = ", ".join(f"{name} {took:.0f} s" for name, took in seconds.items())
        print(f"[run] done in {time.perf_counter() - started:.0f} s ({timings})")
        print(
            f"[run] the run folder takes {disk.last / 1e6:.0f} MB on disk, at most "
            f"{disk.peak / 1e6:.0f} MB during the run (sampled every {disk.interval:g} s)"
        )
        return artefacts


def disk_bytes(folder: Path) -> int:
    """The bytes the files under ``folder`` take on disk.

    Allocated blocks are counted, so a sparse file counts what it holds; files that vanish
    while it walks are skipped.
    """
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_blocks * 512
            except FileNotFoundError:
                continue
    return total


class DiskUse:
    """The disk use of a folder while a block runs: sampled in a thread, and at the end.

    Args:
        folder: the folder to watch.
        interval: seconds between samples.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> with DiskUse(folder, interval=0.01) as disk:
        ...     _ = (folder / "a").write_bytes(b"x" * 100_000)
        >>> disk.peak >= disk.last >= 100_000
        True
    """

    def __init__(self, folder: Path, interval: float = 1.0) -> None:
        self.folder, self.interval = Path(folder), interval
        self.peak = self.last = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _sample(self) -> None:
        self.last = disk_bytes(self.folder)
        self.peak = max(self.peak, self.last)

    def _watch(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    def __enter__(self) -> DiskUse:
        self._sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()


def collect_dataset(
    path: Path,
    write: Callable[[Path], OfflineDataset],
    expect: Mapping[str, Any],
    *,
    redo: bool,
) -> Path:
    """Reuse the dataset at ``path`` if it matches ``expect``, or collect it with ``write``.

    A redo writes beside the old dataset and swaps only once the new one is complete, so an
    interrupted redo loses nothing.
    """
    if path.exists() and not redo:
        OfflineDataset.load(path, expect=expect)
        print(f"[collect] reusing {path}")
        return path
    target = path.with_name(path.name + ".redo") if path.exists() else path
    shutil.rmtree(target, ignore_errors=True)
    start = time.perf_counter()
    dataset = write(target)
    if target != path:
        shutil.rmtree(path)
        target.rename(path)
    rows = {name: dataset[name].shape[0] for name in dataset.split_names}
    print(f"[collect] wrote {path} in {time.perf_counter() - start:.1f} s: rows per split {rows}")
    return path


@torch.no_grad()
def encode_rows(model: RSSMWorldModel, rows: TensorDictBase, chunk: int = 2048) -> TensorDict:
    """Single-image latents (no history) of dataset rows, in chunks."""
    keys = ["pixels", "proprio"] if model.config.proprio_dim else ["pixels"]
    pieces = [
        model.encode_single(rows[i : i + chunk].select(*keys).to_tensordict())
        for i in range(0, rows.shape[0], chunk)
    ]
    return torch.cat(pieces)


def _die_with_parent() -> None:
    """On Linux, have this process killed when the one that started it dies.

    A recipe killed with SIGKILL cannot stop its workers: without this they would train on for
    minutes and write their filters into a folder that the next run already works in.
    """
    if sys.platform != "linux":
        return
    parent = multiprocessing.parent_process()
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if parent is not None and os.getppid() != parent.pid:
        os._exit(1)  # the parent died before the request was made


# prctl's option that sends the process a signal when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _start_worker() -> None:
    _die_with_parent()
    torch.set_num_threads(1)
    reuse_freed_memory()


def run_in_processes(function: Callable[[Any], Any], jobs: Sequence[Any], workers: int) -> list:
    """Call ``function(job)`` for every job, in up to ``workers`` processes of one torch thread.

    Independent trainings (a recipe's filters) then use every core without the
    slowdown of torch threads that wait on each other. ``function`` and the jobs must pickle
    (a module-level function, frozen dataclasses); processes are spawned, not forked. On
    Linux the workers die with the calling process, even when it is killed with SIGKILL. With
    one worker or one job, the jobs run here, in order.

    Args:
        function: the work of one job.
        jobs: the jobs.
        workers: processes at most.

    Returns:
        The jobs' results, in the order of ``jobs``.

    Raises:
        Whatever a job raised (the others still finish).
    """
    if workers <= 1 or len(jobs) <= 1:
        return [function(job) for job in jobs]
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        min(workers, len(jobs)), mp_context=context, initializer=_start_worker
    ) as pool:
        futures = [pool.submit(function, job) for job in jobs]
        return [future.result() for future in futures]
