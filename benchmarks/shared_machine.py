"""Step time beside a busy process, against the same run alone: the shared-machine cliff.

Run from the repository root on an otherwise idle machine:
``python -m benchmarks.shared_machine [--steps 10]``. It times training steps of the Dubins
``quick`` world model (the stage where the slowdown was found), each measurement in a fresh
process, alone and beside one busy process (a Python loop spinning on one core). Two thread
settings are compared: torch's default (one thread per core) and the recipes' default, the
count `choose_threads` measures as the process starts. Each line gives the step time and its
ratio against the same setting alone; the recipes' default aims at 2x or less.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import torch

from anysafe_trl.threads import use_threads
from anysafe_trl.world_models import RSSMWorldModel
from benchmarks.world_model_speed import training_steps_per_second
from recipes.dubins import PRESETS

DEFAULT, CHOSEN = "torch default", "choose_threads"


def worker(setting: str, steps: int) -> None:
    """Print the thread count and the seconds per world-model training step."""
    if setting == CHOSEN:
        use_threads()
    config = PRESETS["quick"][1].world_model
    torch.manual_seed(0)
    model = RSSMWorldModel(config.model)
    rate = training_steps_per_second(
        model, config.training.batch_size, config.training.slice_len, steps
    )
    print(torch.get_num_threads(), 1 / rate)


def measure(setting: str, steps: int) -> tuple[int, float]:
    """``(threads, seconds per step)`` of one worker process."""
    command = [sys.executable, "-m", "benchmarks.shared_machine", "--worker", setting]
    output = subprocess.run(
        [*command, "--steps", str(steps)], check=True, capture_output=True, text=True
    ).stdout.split()
    return int(output[-2]), float(output[-1])


def main() -> None:
    """Print both settings alone and beside a busy process, with the ratios."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--worker", choices=(DEFAULT, CHOSEN))
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.steps)
        return
    alone = {setting: measure(setting, args.steps) for setting in (DEFAULT, CHOSEN)}
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(2.0)  # let the scheduler see the busy core
        beside = {setting: measure(setting, args.steps) for setting in (DEFAULT, CHOSEN)}
    finally:
        spinner.kill()
        spinner.wait()
    print("| threads setting | alone: threads, s/step | beside a busy process | ratio |")
    print("|---|---|---|---|")
    for setting in (DEFAULT, CHOSEN):
        (threads_alone, alone_step), (threads_beside, beside_step) = (
            alone[setting],
            beside[setting],
        )
        print(
            f"| {setting} | {threads_alone}, {alone_step:.3f} | {threads_beside}, "
            f"{beside_step:.3f} | {beside_step / alone_step:.2f}x |"
        )


if __name__ == "__main__":
    main()
