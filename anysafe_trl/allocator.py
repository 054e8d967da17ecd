"""Keep the memory torch frees on the CPU in the process, so training steps do not fault it in.

torch's CPU tensors come from ``malloc``. glibc maps a block larger than its *mmap threshold*
straight from the kernel and unmaps it when it is freed, and it returns free memory at the top
of its heap to the kernel once more than its *trim threshold* is free. A training step allocates
and frees the same large activations every step, so with glibc's defaults each step maps tens of
thousands of fresh pages, and the kernel zeroes every one of them on first touch: a fifth of a
world-model step on a 2-core machine (`python -m benchmarks.world_model_speed` shows both).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["LARGEST_MMAP_THRESHOLD", "reuse_freed_memory"]

# glibc's mallopt parameters (malloc.h), and the largest mmap threshold it accepts on a 64-bit
# machine (half its heap size): blocks above it are mapped whatever the setting.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
LARGEST_MMAP_THRESHOLD = 32 * 2**20


def reuse_freed_memory() -> bool:
    """Tell glibc to keep freed blocks of up to 32 MiB for the next allocation.

    It raises the mmap threshold to the largest value glibc accepts
    ([`LARGEST_MMAP_THRESHOLD`][]) and turns trimming off. The process's resident memory then
    stays near its peak instead of shrinking between steps. It applies to the whole process
    and lasts until it exits; call it once, before training.

    Returns:
        ``True`` where the C library is glibc and took both settings; ``False`` elsewhere,
        where nothing changes.

    Examples:
        >>> reuse_freed_memory() in (True, False)
        True
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trimmed = mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)
    mapped = mallopt(_M_MMAP_THRESHOLD, LARGEST_MMAP_THRESHOLD)
    return bool(trimmed and mapped)
