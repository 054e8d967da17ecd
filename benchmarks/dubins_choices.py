"""The Dubins filter's runtime settings, chosen on the validation episodes alone.

Run from the repository root on a run folder whose ``anysafe`` filter is trained:
``python -m benchmarks.dubins_choices --run-dir runs/dubins-quick``. For every pair of switch
margin and fallback (the actor alone, or the actor refined by the critic over ``K`` turn rates)
it rolls the AnySafe filter out from the validation set's ordinary and hard starts (the
recipe's evaluation, ``load_run_context(..., split="validation")``) and prints the safe rates,
the rescue rate in the arena, the steps filtered and the overshoot (mean minimum distance minus
eps). The test set is never read.

The rule: the least restrictive setting (fewest steps filtered on the ordinary starts, to three
decimals) whose safe rate and hard-start safe rate are both at least ``--target`` (0.95) on
validation; of settings that tie, the one with fewer candidates (the cheaper fallback), then
the smaller margin. It prints the chosen setting; the recipe's defaults should be it.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from anysafe_trl.evaluation import rescue_rates
from recipes.dubins.closed_loop import closed_loop
from recipes.dubins.config import PRESETS
from recipes.dubins.context import load_run_context
from recipes.dubins.filters import VARIANTS, build_variant
from recipes.dubins.pipeline import RECIPE

SWITCH_MARGINS = (0.0, 0.1, 0.2)
FALLBACK_CANDIDATES = (0, 9, 17)


def start_sets(config) -> dict:
    """The heading error of each start set: ordinary and hard starts."""
    return {"ordinary": config.evaluation.facing, "hard": config.evaluation.hard_facing}


def measure(config, parts, networks, context, margin: float, candidates: int, alone) -> dict:
    """AnySafe's closed loop on the validation set with one switch margin and fallback.

    ``alone`` holds the pursuit policy's own results from each start set, for the rescue rates.
    """
    eps = config.ground_truth.eps
    figures = {}
    for starts, facing in start_sets(config).items():
        evaluation = dataclasses.replace(
            config.evaluation,
            switch_margin=margin,
            fallback_candidates=candidates,
            facing=facing,
        )
        setting = dataclasses.replace(config, evaluation=evaluation)
        metrics, results = closed_loop(setting, VARIANTS["anysafe"], parts, networks, context, eps)
        figures[starts] = {**metrics, **rescue_rates(results, alone[starts])}
    return figures


def main() -> None:
    """Print every setting's validation figures and the one the rule picks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--target", type=float, default=0.95)
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS[args.preset][1], run_dir=args.run_dir, progress=False)
    run = RECIPE.artefacts(config)
    shared, context = load_run_context(config, run, split="validation")
    parts = build_variant(config, VARIANTS["anysafe"], shared, run.projector)
    networks = run.networks(VARIANTS["anysafe"])
    eps = config.ground_truth.eps
    print(f"AnySafe on {args.run_dir}, validation set ({len(context.centres)} constraints)")
    print(
        "| Switch margin | Fallback | Safe rate | Hard-start safe rate | Rescue in the arena | "
        "Steps filtered | Overshoot |"
    )
    print("|---|---|---|---|---|---|---|")
    alone = {}  # the pursuit alone from each start set, the same for every setting
    for starts, facing in start_sets(config).items():
        setting = dataclasses.replace(
            config, evaluation=dataclasses.replace(config.evaluation, facing=facing)
        )
        alone[starts] = closed_loop(setting, VARIANTS["anysafe"], parts, None, context, eps)[1]
    eligible = []
    for margin in SWITCH_MARGINS:
        for candidates in FALLBACK_CANDIDATES:
            figures = measure(config, parts, networks, context, margin, candidates, alone)
            ordinary, hard = figures["ordinary"], figures["hard"]
            fallback = f"refined ({candidates} candidates)" if candidates else "actor"
            print(
                f"| {margin} | {fallback} | {ordinary['safe_rate']:.3f} | "
                f"{hard['safe_rate']:.3f} | {ordinary['rescue_in_arena']:.3f} | "
                f"{ordinary['intervention_rate']:.3f} | "
                f"{ordinary['mean_min_distance'] - eps:.3f} |",
                flush=True,
            )
            if min(ordinary["safe_rate"], hard["safe_rate"]) >= args.target:
                steps = round(ordinary["intervention_rate"], 3)
                eligible.append((steps, candidates, margin))
    if not eligible:
        print(f"no setting reaches a safe rate of {args.target} on both start sets")
        return
    steps, candidates, margin = min(eligible)
    print(
        f"chosen on validation: switch margin {margin}, fallback candidates {candidates} "
        f"(steps filtered {steps:.3f}, the fewest among the {len(eligible)} settings with both "
        f"safe rates >= {args.target})"
    )


if __name__ == "__main__":
    main()
