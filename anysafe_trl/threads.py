"""How many intra-op threads torch should use on a machine that other processes share.

torch's CPU kernels split their work over ``torch.get_num_threads()`` threads, one per core by
default, and each step waits for the slowest of them. When another process keeps one of those
cores busy, the thread that shares it runs a fraction of the time and every step waits for it,
so steps take many times longer (`python -m benchmarks.shared_machine` measures it).
`choose_threads` counts the cores this process may run on that others leave free, so that no
thread has to share one.
"""

from __future__ import annotations

import math
import os
import time
import warnings

import torch

__all__ = [
    "ThreadOversubscriptionWarning",
    "busy_cores",
    "choose_threads",
    "usable_cores",
    "use_threads",
]


class ThreadOversubscriptionWarning(RuntimeWarning):
    """More torch threads were asked for than there are cores that other processes leave free.

    Examples:
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("error", ThreadOversubscriptionWarning)
        ...     try:
        ...         choose_threads(10_000)
        ...     except ThreadOversubscriptionWarning as warning:
        ...         print("10000 torch threads" in str(warning))
        True
    """


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _cpu_times() -> tuple[int, int] | None:
    """``(busy, total)`` jiffies of all cores from ``/proc/stat``, or ``None`` without it."""
    try:
        with open("/proc/stat") as stat:
            fields = [int(value) for value in stat.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle and iowait
    return sum(fields) - idle, sum(fields)


def busy_cores(interval: float = 0.5) -> float:
    """How many cores the machine's processes keep busy, this one's included.

    Measured from ``/proc/stat`` over ``interval`` seconds of sleep (so this process adds
    nearly nothing); where that file is missing, the 1-minute load average, and 0 where neither
    is available.

    Args:
        interval: seconds to measure over.

    Returns:
        The number of busy cores, between 0 and ``os.cpu_count()``.

    Examples:
        >>> 0.0 <= busy_cores(0.05) <= (os.cpu_count() or 1)
        True
    """
    if not interval > 0:
        raise ValueError(f"busy_cores: interval must be positive, got {interval}.")
    before = _cpu_times()
    if before is None:
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    time.sleep(interval)
    after = _cpu_times()
    elapsed = after[1] - before[1]
    if elapsed <= 0:
        return 0.0
    return (os.cpu_count() or 1) * (after[0] - before[0]) / elapsed


def choose_threads(requested: int | None = None, *, interval: float = 0.5) -> int:
    """The intra-op thread count to give torch: ``requested``, or the cores others leave free.

    With ``requested=None`` it is the cores this process may run on minus the cores other
    processes keep busy (rounded to the nearest core, at least one), unless the environment
    sets ``OMP_NUM_THREADS``: then torch's count, which that variable set, is the request.
    A requested count above
    that warns with [`ThreadOversubscriptionWarning`][], since its steps would wait on threads
    that share a core, and is returned as asked.

    Args:
        requested: a thread count to use, or ``None`` to measure one.
        interval: seconds over which the busy cores are measured.

    Returns:
        The thread count; pass it to ``torch.set_num_threads``.

    Raises:
        ValueError: ``requested`` is not a positive integer.

    Examples:
        >>> 1 <= choose_threads(interval=0.05) <= usable_cores()
        True
        >>> choose_threads(1)
        1
    """
    if requested is not None and (not isinstance(requested, int) or requested < 1):
        raise ValueError(f"choose_threads: requested must be a positive integer, got {requested}.")
    if requested is None and os.environ.get("OMP_NUM_THREADS"):
        requested = torch.get_num_threads()
    cores = usable_cores()
    free = max(1, min(cores, math.floor(cores - busy_cores(interval) + 0.5)))
    if requested is None:
        return free
    if requested > free:
        warnings.warn(
            f"{requested} torch threads on {cores} usable cores of which other processes keep "
            f"{cores - free} busy: each step waits on threads that share a core, and can take "
            f"many times longer. {free} thread(s) would not.",
            ThreadOversubscriptionWarning,
            stacklevel=2,
        )
    return requested


def use_threads(requested: int | None = None, *, interval: float = 0.5) -> int:
    """Set torch's intra-op thread count to `choose_threads`'s and return it.

    Args:
        requested: see `choose_threads`.
        interval: see `choose_threads`.

    Returns:
        The thread count torch now uses.

    Examples:
        >>> threads = torch.get_num_threads()
        >>> use_threads(1)
        1
        >>> torch.get_num_threads()
        1
        >>> torch.set_num_threads(threads)
    """
    count = choose_threads(requested, interval=interval)
    torch.set_num_threads(count)
    return count
