"""Collection rate of the Franka sweep dataset: one process against several.

Run from the repository root, with the machine to itself: ``python -m
benchmarks.franka_collection [--preset quick --workers 1 2 --repeats 3]``. Each worker count
collects the preset's dataset (its env, episodes and steps; by default the ``quick`` one, 64 px
pixels), seeded per episode, into a scratch folder with `collect_franka_sweep_dataset`, and
then, as a second call, the first half of its episodes. One worker plays the episodes in its
process; ``N`` share them between that process and the ``N - 1`` workers of a torchrl
`ParallelEnv`. Every call runs in a fresh process, as a recipe's collection does, and the
calls alternate between the worker counts for ``--repeats`` rounds. For each count it prints

- the environment steps per second of the whole call, from the call to the written dataset,
  the workers' start and shutdown included (median over the rounds);
- the marginal rate: the steps the second half of the episodes adds over the seconds it adds
  (medians), in which that fixed cost cancels;
- each rate's ratio against the one-worker row, and the whole-call ratio of every round.

Every count must write the same dataset, and the last line says whether they did.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from anysafe_trl.tasks.franka_sweep import collect_franka_sweep_dataset
from recipes.franka_sweep import PRESETS


def timed_collection(preset: str, folder: Path, episodes: int, workers: int):
    """The dataset's fingerprint, its environment steps and the seconds collecting it took.

    The dataset is deleted once measured: the paper's takes 5.7 GB, and a run collects it
    twice per round.
    """
    config = PRESETS[preset][1]
    start = time.perf_counter()
    data = collect_franka_sweep_dataset(
        folder,
        {"train": episodes},
        config.env,
        steps=config.collect.steps,
        scripted_fraction=config.collect.scripted_fraction,
        seeding="per_episode",
        workers=workers,
        progress=False,
    )
    seconds = time.perf_counter() - start
    frames = data["train"].shape[0] - episodes  # every row but an episode's first is a step
    fingerprint = data.fingerprint
    del data
    shutil.rmtree(folder)
    return fingerprint, frames, seconds


def in_fresh_process(*args):
    """`timed_collection` in a process of its own, started for it and ended after it."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=context, max_tasks_per_child=1) as pool:
        return pool.submit(timed_collection, *args).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", choices=["quick", "paper"], default="quick")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.workers[0] != 1:
        parser.error("--workers must start with 1: it is the baseline of the ratios")
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    config = PRESETS[args.preset][1]
    collect = config.collect
    episodes = sum(collect.episodes().values())
    whole = {workers: [] for workers in args.workers}
    half = {workers: [] for workers in args.workers}
    fingerprints = {}
    with tempfile.TemporaryDirectory() as folder:
        for round_ in range(args.repeats):
            for workers in args.workers:
                scratch = Path(folder) / f"{round_}-{workers}"
                fingerprint, frames, seconds = in_fresh_process(
                    args.preset, scratch / "whole", episodes, workers
                )
                whole[workers].append((frames, seconds))
                half[workers].append(
                    in_fresh_process(args.preset, scratch / "half", episodes // 2, workers)[1:]
                )
                fingerprints[workers] = fingerprint
    frames, half_frames = whole[1][0][0], half[1][0][0]
    seconds = {w: statistics.median(s for _, s in whole[w]) for w in args.workers}
    half_seconds = {w: statistics.median(s for _, s in half[w]) for w in args.workers}
    rate = {w: frames / seconds[w] for w in args.workers}
    marginal = {w: (frames - half_frames) / (seconds[w] - half_seconds[w]) for w in args.workers}
    print(
        f"{args.preset} dataset: {episodes} episodes of {collect.steps} steps, "
        f"{config.env.image_size} px pixels; medians of {args.repeats} round(s)"
    )
    print(
        f"{'workers':>7} {'steps/s':>8} {'vs 1 worker':>12} "
        f"{'marginal steps/s':>17} {'vs 1 worker':>12}  whole-call ratio of each round"
    )
    for w in args.workers:
        rounds = " ".join(
            f"{one[1] / many[1]:.2f}" for one, many in zip(whole[1], whole[w], strict=True)
        )
        print(
            f"{w:>7} {rate[w]:>8.0f} {rate[w] / rate[1]:>12.2f} "
            f"{marginal[w]:>17.0f} {marginal[w] / marginal[1]:>12.2f}  {rounds}"
        )
    same = len(set(fingerprints.values())) == 1
    print(f"every worker count wrote the same dataset (fingerprint): {same}")


if __name__ == "__main__":
    main()
