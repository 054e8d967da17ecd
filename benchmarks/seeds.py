"""A recipe over several seeds: one run folder per seed, and the spread of its headline figures.

Run from the repository root: ``python -m benchmarks.seeds --recipe dubins --seeds 3`` runs the
whole ``quick`` pipeline once per seed ``0, 1, 2`` (the seed drives the data, the world model,
the projector, the calibration draw and the filter), each as its own
``python -m recipes.RECIPE`` process in ``ROOT/seed-S`` (``ROOT``: ``runs/seeds-RECIPE-PRESET``
by default). An interrupted call resumes: each recipe resumes its own folder, and a finished
seed is only re-read. ``--vary filter`` changes the filter's seed alone and copies the first
seed's folder to start each other one from, so that the later seeds retrain only the filter and
evaluate on the first seed's world model: ``python -m benchmarks.seeds --recipe franka_sweep
--vary filter``. Seed 0 is each recipe's default run.

It prints and writes ``ROOT/seeds.md`` and ``ROOT/seeds.json``: for each headline figure of the
test set, its value per seed, mean, min and max. Arguments after ``--`` go to every recipe call
(for example ``-- --threads 2``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

# Seed settings of each recipe: the CLI option that sets each stage's seed, and the offset added
# to the seed, so that seed 0 is the recipe's default run.
SEED_OPTIONS = {
    "dubins": {
        "all": {
            "--collect.seed": 0,
            "--world-model.training.seed": 0,
            "--projector.seed": 0,
            "--calibration.seed": 0,
            "--filter.training.seed": 0,
        },
        "filter": {"--filter.training.seed": 0},
    },
    "franka_sweep": {
        "all": {
            "--collect.seed": 0,
            "--constraints.seed": 1,
            "--world-model.training.seed": 0,
            "--projector.seed": 0,
            "--filter.training.seed": 0,
        },
        "filter": {"--filter.training.seed": 0},
    },
}

# Headline figures of each recipe's test set, as paths into metrics.json.
HEADLINES = {
    "dubins": {
        "FPR": ("test", "variants", "anysafe", "fpr"),
        "Recall": ("test", "variants", "anysafe", "recall"),
        "B.Acc.": ("test", "variants", "anysafe", "balanced_accuracy"),
        "Safe rate": ("test", "variants", "anysafe", "safe_rate"),
        "Hard-start safe rate": ("test", "hard_starts", "anysafe", "safe_rate"),
        "Rescue rate": ("test", "variants", "anysafe", "rescue_rate"),
        "Rescue in the arena": ("test", "variants", "anysafe", "rescue_in_arena"),
        "Steps filtered": ("test", "variants", "anysafe", "intervention_rate"),
        "Oracle's steps filtered": ("test", "oracle", "intervention_rate"),
        "Overshoot (eps 0.5)": ("test", "calibration", "0.5", "overshoot"),
        "Oracle's overshoot (eps 0.5)": ("test", "calibration", "0.5", "oracle_overshoot"),
        "Deployed-fallback FPR": ("test", "variants", "anysafe", "deployed_grid", "fpr"),
        "Deployed-fallback recall": ("test", "variants", "anysafe", "deployed_grid", "recall"),
    },
    "franka_sweep": {
        "Unfiltered success": ("test", "filters", "unfiltered", "success_rate"),
        "Always the fallback: success": ("test", "filters", "always_fallback", "success_rate"),
        "Always the fallback: negative sweeps' progress kept": (
            "test",
            "negative",
            "always_fallback",
            "kept_progress",
        ),
        "Fixed filters (nearest region): success": (
            "test",
            "filters",
            "fixed_nearest_region",
            "success_rate",
        ),
        **{
            f"{name} ({check}, alpha {alpha})": (
                "test",
                sweeps,
                f"anysafe{suffix}_alpha{alpha}",
                key,
            )
            for alpha in ("0.1", "0.01")
            for suffix, check in (("", "critic"), ("_imagined", "imagined"))
            for name, sweeps, key in (
                ("Success", "filters", "success_rate"),
                ("Steps filtered while far", "filters", "steps_filtered_while_far"),
                ("Kept progress", "filters", "kept_progress"),
                ("Off the table", "filters", "off_table_rate"),
                ("Negative sweeps: steps filtered", "negative", "steps_filtered"),
                ("Negative sweeps: progress kept", "negative", "kept_progress"),
            )
        },
    },
}


def seed_options(recipe: str, seed: int, vary: str = "all") -> list[str]:
    """The command-line options that seed ``recipe``'s stages (``vary``: all, or the filter).

    Examples:
        >>> seed_options("dubins", 2, "filter")
        ['--filter.training.seed', '2']
    """
    options = SEED_OPTIONS[recipe][vary].items()
    return [text for option, offset in options for text in (option, str(seed + offset))]


def recipe_command(recipe: str, preset: str, folder: Path, seed: int, vary: str, extra) -> list:
    """The ``python -m recipes.RECIPE`` call of one seed."""
    command = [sys.executable, "-m", f"recipes.{recipe}", preset, "--run-dir", str(folder)]
    return [*command, *seed_options(recipe, seed, vary), "--no-progress", *extra]


def read_figure(metrics: dict, path: tuple[str, ...]) -> float | None:
    """The value at ``path`` in a metrics tree, ``None`` where the run has none."""
    value = metrics
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def spread(values: list[float | None]) -> dict:
    """Per-seed values with their mean, min and max (over the seeds that have one)."""
    present = [value for value in values if value is not None]
    if not present:
        return {"per_seed": values, "mean": None, "min": None, "max": None}
    return {
        "per_seed": values,
        "mean": sum(present) / len(present),
        "min": min(present),
        "max": max(present),
    }


def table(summary: dict, seeds: list[int]) -> list[str]:
    """The markdown table of the summary."""

    def cell(value):
        return "n/a" if value is None else f"{value:.3f}"

    lines = [
        "| Figure (test set) | " + " | ".join(f"seed {s}" for s in seeds) + " | Mean | Min | Max |",
        "|---|" + "---|" * (len(seeds) + 3),
    ]
    for name, figure in summary.items():
        values = [*figure["per_seed"], figure["mean"], figure["min"], figure["max"]]
        lines.append(f"| {name} | " + " | ".join(cell(v) for v in values) + " |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", choices=sorted(SEED_OPTIONS), default="dubins")
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--vary", choices=("all", "filter"), default="all")
    parser.add_argument("--root", type=Path, default=None)
    parser.add_argument("extra", nargs="*", help="options for every recipe call, after --")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}.")
    root = args.root or Path("runs") / f"seeds-{args.recipe}-{args.preset}"
    seeds = list(range(args.seeds))
    runs, seconds = [], []
    for seed in seeds:
        folder = root / f"seed-{seed}"
        if args.vary == "filter" and seed > 0 and not folder.exists():
            # start from the first seed's artefacts: only the filter's seed differs, so the
            # recipe reuses the dataset, world model, projector and calibration
            shutil.copytree(root / "seed-0", folder)
        command = recipe_command(args.recipe, args.preset, folder, seed, args.vary, args.extra)
        print(f"[seeds] seed {seed}: {' '.join(command)}", flush=True)
        start = time.monotonic()
        subprocess.run(command, check=True)
        seconds.append(time.monotonic() - start)
        runs.append(json.loads((folder / "metrics.json").read_text()))
    summary = {
        name: spread([read_figure(metrics, path) for metrics in runs])
        for name, path in HEADLINES[args.recipe].items()
    }
    header = (
        f"`python -m benchmarks.seeds --recipe {args.recipe} --preset {args.preset} --seeds "
        f"{args.seeds} --vary {args.vary}`: {len(seeds)} seeds, "
        f"{'every stage' if args.vary == 'all' else 'the filter alone'} seeded; this call's "
        "time per seed (a resumed or finished seed counts only what ran now): "
        + ", ".join(f"{wall:.0f} s" for wall in seconds)
        + "."
    )
    lines = [header, "", *table(summary, seeds)]
    (root / "seeds.md").write_text("\n".join(lines) + "\n")
    (root / "seeds.json").write_text(json.dumps({"seeds": seeds, "figures": summary}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
