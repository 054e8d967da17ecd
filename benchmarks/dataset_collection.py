"""Wall-clock time to collect the Dubins dataset at the recipe's preset sizes.

Run from the repository root: ``python -m benchmarks.dataset_collection [--presets ...]``.
As a baseline measured in the same run, the same number of bytes is written to a plain
memory-mapped file; the ratio says how far collection is from the disk's own speed.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from anysafe_trl.tasks.dubins import collect_dubins_dataset
from recipes.dubins import PRESETS


def folder_bytes(path: Path) -> int:
    return sum(item.stat().st_size for item in path.rglob("*") if item.is_file())


def raw_write_seconds(num_bytes: int, folder: Path) -> float:
    block = np.full(1 << 24, 255, dtype=np.uint8)
    start = time.perf_counter()
    target = np.memmap(folder / "raw.bin", dtype=np.uint8, mode="w+", shape=(num_bytes,))
    for offset in range(0, num_bytes, block.size):
        chunk = min(block.size, num_bytes - offset)
        target[offset : offset + chunk] = block[:chunk]
    target.flush()
    del target
    return time.perf_counter() - start


def main() -> None:
    """Collect each preset's dataset into a scratch folder and print its timings."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", nargs="+", default=["quick", "paper"], choices=list(PRESETS))
    parser.add_argument("--scratch", type=Path, default=None, help="folder for the scratch data")
    args = parser.parse_args()
    print(
        f"{'preset':>7} {'episodes':>9} {'images':>8} {'size':>5} {'GB':>6} {'seconds':>8} "
        f"{'images/s':>9} {'vs raw write':>13}"
    )
    for name in args.presets:
        config = PRESETS[name][1]
        scratch = Path(tempfile.mkdtemp(dir=args.scratch))
        try:
            start = time.perf_counter()
            dataset = collect_dubins_dataset(
                scratch / "dataset",
                config.collect.episodes(),
                config.env,
                seed=config.collect.seed,
                num_envs=config.collect.num_envs,
                progress=False,
            )
            seconds = time.perf_counter() - start
            images = sum(dataset[split].shape[0] for split in dataset.split_names)
            size = folder_bytes(scratch / "dataset")
            raw = raw_write_seconds(size, scratch)
            episodes = sum(config.collect.episodes().values())
            print(
                f"{name:>7} {episodes:>9} {images:>8} {config.env.image_size:>5} "
                f"{size / 1e9:>6.2f} "
                f"{seconds:>8.1f} {images / seconds:>9.0f} {seconds / raw:>12.1f}x"
            )
        finally:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
