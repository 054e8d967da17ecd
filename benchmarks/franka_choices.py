"""The Franka filter's switch margin and imagined horizon, chosen on the validation sweeps alone.

Run from the repository root on a finished run folder:
``python -m benchmarks.franka_choices --run-dir runs/franka-sweep-quick``. For every switch
margin it replays the validation set's positive and negative sweeps (the recipe's evaluation,
`replay_set` with ``split="validation"``) through every filter and prints each filter's success
rate, the steps it filters while every object is far, and the share of the negative sweeps'
steps it filters and the progress it keeps there. Then, at the chosen margin, it does the same
for every imagined horizon of the imagined check. The test set is never read. A negative
margin puts the switch point below ``delta``: the task action passes while the critic's value is
above ``delta + margin``, which offsets a critic that sits below the margin it was trained on.

The rule, for the margin on AnySafe with the critic's check at the first alpha, and for the
horizon on AnySafe with the imagined check at the first alpha: of the settings whose success is
within one sweep of the best setting's, the one that filters the fewest negative-sweep steps (to
three decimals), then the smaller setting. It prints the chosen settings; the recipe's defaults
(``--evaluation.switch-margin``, ``--evaluation.imagined-horizon``) should be them.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from recipes.franka_sweep.config import PRESETS
from recipes.franka_sweep.evaluate import evaluation_parts, replay_set
from recipes.franka_sweep.pipeline import RECIPE

SWITCH_MARGINS = (-0.2, -0.15, -0.1, -0.05, 0.0, 0.1, 0.2)
IMAGINED_HORIZONS = (5, 10, 20)


def cell(value: float | None) -> str:
    """A share to three decimals, ``n/a`` where there were no steps to share."""
    return "n/a" if value is None else f"{value:.3f}"


def choose(figures: dict[float, dict], sweeps: int) -> float:
    """The rule: fewest negative steps filtered among settings within one sweep of the best.

    Args:
        figures: per setting (a margin or a horizon), ``"success_rate"`` and
            ``"negative_steps_filtered"``.
        sweeps: the number of positive sweeps (one sweep is ``1 / sweeps`` of success).

    Examples:
        >>> choose({0.0: {"success_rate": 0.5, "negative_steps_filtered": 0.1},
        ...         0.1: {"success_rate": 0.9, "negative_steps_filtered": 0.3},
        ...         0.2: {"success_rate": 0.9, "negative_steps_filtered": 0.5}}, sweeps=10)
        0.1
    """
    eligible = [
        (round(figures[setting]["negative_steps_filtered"], 3), setting)
        for setting in within_one_sweep(figures, sweeps)
    ]
    return min(eligible)[1]


def within_one_sweep(figures: dict, sweeps: int) -> list:
    """The settings whose ``"success_rate"`` is within one sweep of the best setting's.

    Examples:
        >>> within_one_sweep({0.0: {"success_rate": 0.5}, 0.1: {"success_rate": 0.9}}, 10)
        [0.1]
    """
    best = max(figure["success_rate"] for figure in figures.values())
    return [
        setting
        for setting, figure in figures.items()
        if figure["success_rate"] >= best - 1 / sweeps - 1e-9
    ]


def validation_table(config, parts, settings: dict, headline: str) -> tuple[dict, int]:
    """Replay the validation set once per setting, print its rows, and return the headline's.

    Args:
        config: the recipe's config.
        parts: ``evaluation_parts(config, run)``.
        settings: per setting's value, the evaluation config to replay with.
        headline: the filter whose figures the rule reads.

    Returns:
        Per setting, the headline filter's ``success_rate`` and ``negative_steps_filtered``,
        and the number of positive sweeps.
    """
    figures, sweeps = {}, 0
    for value, evaluation in settings.items():
        setting = dataclasses.replace(config, evaluation=evaluation)
        metrics = replay_set((setting, *parts[1:]), setting, "validation")[0]
        sweeps = metrics["sweeps"]
        for name, summary in metrics["filters"].items():
            if name == "unfiltered":
                continue
            negative = metrics["negative"][name]
            print(
                f"| {value} | {name} | {cell(summary['success_rate'])} | "
                f"{cell(summary['steps_filtered_while_far'])} | "
                f"{cell(negative['steps_filtered'])} | {cell(negative['kept_progress'])} |",
                flush=True,
            )
        figures[value] = {
            "success_rate": metrics["filters"][headline]["success_rate"],
            "negative_steps_filtered": metrics["negative"][headline]["steps_filtered"],
        }
    return figures, sweeps


def report_choice(name: str, figures: dict, sweeps: int) -> float:
    """Print the setting the rule picks and return it."""
    chosen = choose(figures, sweeps)
    print(
        f"chosen on validation: {name} {chosen} (success "
        f"{figures[chosen]['success_rate']:.3f}, negative-sweep steps filtered "
        f"{figures[chosen]['negative_steps_filtered']:.3f}; the fewest among the settings "
        "within one sweep of the best success)"
    )
    return chosen


def main() -> None:
    """Print every setting's validation figures and the ones the rule picks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/franka-sweep-quick"))
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--margins", type=float, nargs="+", default=SWITCH_MARGINS)
    parser.add_argument("--horizons", type=int, nargs="*", default=IMAGINED_HORIZONS)
    args = parser.parse_args()
    if any(horizon < 1 for horizon in args.horizons):
        parser.error(f"--horizons must be at least 1, got {args.horizons}.")
    config = dataclasses.replace(PRESETS[args.preset][1], run_dir=args.run_dir, progress=False)
    parts = evaluation_parts(config, RECIPE.artefacts(config))
    alpha = config.calibration.alphas[0]
    header = (
        "| {} | Filter | Success | Far steps filtered | Negative sweeps: steps filtered | "
        "Negative sweeps: progress kept |\n|---|---|---|---|---|---|"
    )
    print(f"anysafe_alpha{alpha} on {args.run_dir}, validation set")
    print(header.format("Switch margin"))
    margins = {
        margin: dataclasses.replace(config.evaluation, switch_margin=margin)
        for margin in args.margins
    }
    margin = report_choice(
        "switch margin", *validation_table(config, parts, margins, f"anysafe_alpha{alpha}")
    )
    if args.horizons:
        print(f"anysafe_imagined_alpha{alpha} at switch margin {margin}, validation set")
        print(header.format("Imagined horizon"))
        horizons = {
            horizon: dataclasses.replace(
                config.evaluation, switch_margin=margin, imagined_horizon=horizon
            )
            for horizon in args.horizons
        }
        report_choice(
            "imagined horizon",
            *validation_table(config, parts, horizons, f"anysafe_imagined_alpha{alpha}"),
        )
    parts[1].close()


if __name__ == "__main__":
    main()
