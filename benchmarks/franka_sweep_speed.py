"""Steps per second of the Franka sweep env, with and without rendering, on one core.

Run from the repository root: ``OMP_NUM_THREADS=1 LP_NUM_THREADS=1 taskset -c 0 python -m
benchmarks.franka_sweep_speed`` (``LP_NUM_THREADS`` keeps Mesa's renderer on one thread). Each
row is the mean over ``--steps`` uniformly random actions after a reset; the ratio is against
the same env without pixels, measured in the same run. The brush's planar tracking error and
height over those steps are printed too.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from anysafe_trl.tasks.franka_sweep import FrankaSweepEnv


def run_steps(env: FrankaSweepEnv, steps: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Steps per second, planar tracking errors and brush heights over random actions."""
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3))
    errors, heights = [], []
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, _, info = env.step(action)
        errors.append(info["tracking_error"])
        heights.append(info["brush_height"])
        if terminated:
            env.reset()
    return steps / (time.perf_counter() - start), np.array(errors), np.array(heights)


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
        rate, errors, heights = run_steps(env, args.steps)
        env.close()
        baseline = baseline or rate
        print(f"{name:<16} {rate:>9.0f} {rate / baseline:>13.2f}")
    print(
        f"brush tracking error over {args.steps} random steps: mean {1000 * errors.mean():.1f} mm, "
        f"max {1000 * errors.max():.1f} mm; head centre height {1000 * heights.min():.1f} to "
        f"{1000 * heights.max():.1f} mm (target 21 mm)"
    )


if __name__ == "__main__":
    main()
