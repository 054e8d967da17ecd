"""What checking a dataset's file digests costs when a stage opens it.

``python -m benchmarks.dataset_digests --dataset runs/dubins-quick/dataset``. Times
``OfflineDataset.load`` with ``verify=False`` (metadata digest and file sizes only) and with
``verify=True`` (every split file hashed against the SHA-256 in its metadata, on parallel
threads), against the baseline of reading every file's bytes without hashing, in the same run.
Each is timed three times after a first read that brings the files into the page cache, and the
fastest is kept.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from anysafe_trl.data import OfflineDataset


def read_everything(folder: Path) -> int:
    """Read every file under ``folder`` (the baseline); returns the bytes read."""
    total = 0
    for item in sorted(folder.rglob("*")):
        if item.is_file():
            with open(item, "rb") as handle:
                for block in iter(lambda: handle.read(1 << 22), b""):
                    total += len(block)
    return total


def fastest(function, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    """Print the three times, the hashing rate and the ratios to the plain read."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, required=True)
    args = parser.parse_args()
    size = read_everything(args.dataset)  # warm the page cache
    read = fastest(lambda: read_everything(args.dataset))
    sizes_only = fastest(lambda: OfflineDataset.load(args.dataset, verify=False))
    verified = fastest(lambda: OfflineDataset.load(args.dataset, verify=True))
    print(f"dataset {args.dataset}: {size / 1e9:.2f} GB")
    print(f"  read every byte (baseline): {read:6.2f} s")
    print(f"  load, sizes only:           {sizes_only:6.2f} s ({sizes_only / read:.2f}x the read)")
    print(
        f"  load, every digest checked: {verified:6.2f} s ({verified / read:.2f}x the read, "
        f"{size / 1e9 / verified:.2f} GB/s)"
    )


if __name__ == "__main__":
    main()
