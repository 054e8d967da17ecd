"""Steps per second of the Franka sweep env, with and without rendering, on one core.

Run from the repository root: ``OMP_NUM_THREADS=1 taskset -c 0 python -m
benchmarks.franka_sweep_speed``. Each row is the mean over ``--steps`` random-action steps
after a reset; the ratio is against the same env without pixels, measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from anysafe_trl.envs.franka_sweep import FrankaSweepEnv


def steps_per_second(env: FrankaSweepEnv, steps: int) -> float:
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3))
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, _, _ = env.step(action)
        if terminated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--objects", type=int, default=4)
    args = parser.parse_args()
    settings = [("no pixels", {"pixels": False})] + [
        (f"{size}x{size} pixels", {"image_size": size}) for size in (64, 128, 224)
    ]
    baseline = None
    print(f"{'observation':<16} {'steps/s':>9} {'vs no pixels':>13}")
    for name, overrides in settings:
        env = FrankaSweepEnv(num_objects=args.objects, **overrides)
        rate = steps_per_second(env, args.steps)
        env.close()
        baseline = baseline or rate
        print(f"{name:<16} {rate:>9.0f} {rate / baseline:>13.2f}")


if __name__ == "__main__":
    main()
