"""Collection rate of the Franka sweep dataset: one worker against a torchrl ParallelEnv.

Run from the repository root, with the machine to itself: ``python -m
benchmarks.franka_collection [--episodes 460 --steps 40 --workers 1 2]``. Each worker count
collects the same episodes, seeded per episode, into a scratch folder with
`collect_franka_sweep_dataset` (the ``quick`` preset's env, 64 px pixels; by default as many
episodes as the ``quick`` dataset has), and then, as a second call, the first half of them.
One worker plays the episodes in this process; more share them among the processes of a
`ParallelEnv`, each playing whole episodes. For each count it prints

- the environment steps per second of the whole call, from the call to the written dataset,
  the workers' start and shutdown included;
- the marginal rate: the steps the second half adds over the seconds it adds, in which that
  fixed cost cancels;
- each rate's ratio against the one-worker row of the same run.

Every count must write the same dataset, and the last line says whether they did.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from anysafe_trl.tasks.franka_sweep import collect_franka_sweep_dataset
from recipes.franka_sweep import PRESETS


def timed_collection(folder: Path, episodes: int, steps: int, workers: int):
    """The dataset, its environment steps and the seconds collecting it took."""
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
    return data, frames, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    collect = PRESETS["quick"][1].collect
    quick_episodes = (
        collect.train_episodes
        + collect.val_episodes
        + collect.calibration_episodes
        + collect.test_episodes
    )
    parser.add_argument("--episodes", type=int, default=quick_episodes)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    if args.workers[0] != 1:
        parser.error("--workers must start with 1: it is the baseline of the ratios")
    if args.episodes < 2:
        parser.error("--episodes must be at least 2: the marginal rate needs half of them")
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        whole, marginal, fingerprints = {}, {}, {}
        for workers in args.workers:
            data, frames, seconds = timed_collection(
                scratch / f"workers-{workers}", args.episodes, args.steps, workers
            )
            _, half_frames, half_seconds = timed_collection(
                scratch / f"workers-{workers}-half", args.episodes // 2, args.steps, workers
            )
            whole[workers] = frames / seconds
            marginal[workers] = (frames - half_frames) / (seconds - half_seconds)
            fingerprints[workers] = data.fingerprint
        print(f"{args.episodes} episodes of {args.steps} steps, 64 px pixels")
        print(
            f"{'workers':>7} {'steps/s':>8} {'vs 1 worker':>12} "
            f"{'marginal steps/s':>17} {'vs 1 worker':>12}"
        )
        for workers in args.workers:
            print(
                f"{workers:>7} {whole[workers]:>8.0f} {whole[workers] / whole[1]:>12.2f} "
                f"{marginal[workers]:>17.0f} {marginal[workers] / marginal[1]:>12.2f}"
            )
        same = len(set(fingerprints.values())) == 1
        print(f"every worker count wrote the same dataset (fingerprint): {same}")


if __name__ == "__main__":
    main()
