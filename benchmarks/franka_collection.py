"""Collection rate of the Franka sweep dataset: one worker against a torchrl ParallelEnv.

Run from the repository root, with the machine to itself: ``python -m
benchmarks.franka_collection [--episodes 96 --steps 40 --workers 1 2]``. Each row collects the
same episodes, seeded per episode, into a scratch folder with `collect_franka_sweep_dataset`
(the ``quick`` preset's env, 64 px pixels) and prints environment steps per second from the
call to the written dataset, the workers' start-up included. One worker plays the episodes in
this process; more play them on a `ParallelEnv` of that many processes. The ratio is against
the one-worker row of the same run. Every count must write the same dataset, and the last line
says whether they did.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from anysafe_trl.tasks.franka_sweep import collect_franka_sweep_dataset
from recipes.franka_sweep import PRESETS


def timed_collection(folder: Path, episodes: int, steps: int, workers: int):
    """The dataset and the environment steps per second of collecting it."""
    config = PRESETS["quick"][1]
    start = time.perf_counter()
    data = collect_franka_sweep_dataset(
        folder,
        {"train": episodes},
        config.env,
        steps=steps,
        scripted_fraction=config.collect.scripted_fraction,
        seeding="per_episode",
        workers=workers,
        progress=False,
    )
    seconds = time.perf_counter() - start
    frames = data["train"].shape[0] - episodes  # every row but an episode's first is a step
    return data, frames / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=96)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    if args.workers[0] != 1:
        parser.error("--workers must start with 1: it is the baseline of the ratios")
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        rates, fingerprints = {}, {}
        for workers in args.workers:
            data, rates[workers] = timed_collection(
                scratch / f"workers-{workers}", args.episodes, args.steps, workers
            )
            fingerprints[workers] = data.fingerprint
        print(f"{args.episodes} episodes of {args.steps} steps, 64 px pixels")
        print(f"{'workers':>7} {'steps/s':>8} {'vs 1 worker':>12}")
        for workers, rate in rates.items():
            print(f"{workers:>7} {rate:>8.0f} {rate / rates[1]:>12.2f}")
        same = len(set(fingerprints.values())) == 1
        print(f"every worker count wrote the same dataset (fingerprint): {same}")


if __name__ == "__main__":
    main()
