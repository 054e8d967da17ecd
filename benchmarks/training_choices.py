"""A recipe's training settings, each chosen on the validation episodes alone.

Run from the repository root: ``python -m benchmarks.training_choices --recipe dubins
--setting filter-horizon -- --threads 1``. A training setting (a label's bandwidth, the world
model's steps, the imagination horizon, the filter's updates) changes what is trained, so each
of its values is its own run: ``ROOT/default`` is the recipe's ``quick`` run (``ROOT``:
``runs/choices-RECIPE`` by default) and ``ROOT/SETTING-VALUE`` starts as a copy of it once it
has finished, so that the recipe retrains only the stages the value makes stale. Every run stops
after the filter stage; the benchmark then measures AnySafe on the validation episodes with the
recipe's own evaluation, on the recipe calls' ``--threads``. The test set is never read. An
interrupted call resumes: each recipe resumes its own folder, and a run's figures are kept
beside it (``validation-figures.json``) until its filter changes. Arguments after ``--`` go to
every recipe call.

``--seeds 0 1 2`` repeats every value for each seed (the seed drives every stage, as in
``benchmarks.seeds``; seed ``S > 0`` runs under ``ROOT/seed-S``), and the rule then reads each
figure's mean over the seeds. Seeds can be trained by separate calls side by side (``--seeds 1``
and ``--seeds 2``); a last call with all of them only reads them. The Dubins setting
``combined`` puts today's defaults (5,100 world-model steps, horizon 2, 6,000 updates: the
values chosen one setting at a time, then together by this rule over three seeds) beside the
earlier defaults (``earlier``: 3,400, 4 and 12,000), which win a tie.

The rules, fixed before any value ran; of the values that qualify, the one that filters the
fewest steps (to three decimals), and of values that tie, the cheaper one (listed first):

- Dubins: the values whose safe rate, hard-start safe rate and balanced accuracy on the grid
  are all at least ``--target`` (0.95) qualify; the steps are those filtered from the ordinary
  starts (``load_run_context(..., split="validation")``).
- Franka sweep: the values whose success rate (AnySafe, critic's check, first alpha) is within
  one sweep of the best value's qualify; the steps are those filtered in the negative sweeps
  (``replay_set(..., "validation")``), the rule of ``benchmarks.franka_choices``.

It prints a table and the chosen value and writes them to ``ROOT/SETTING.md`` and
``ROOT/SETTING.json``; the recipe's default should be the chosen value.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from anysafe_trl._io import atomic_path
from anysafe_trl.evaluation import rescue_rates
from anysafe_trl.pipeline.cli import recipe_config
from anysafe_trl.pipeline.provenance import is_current, record_inputs
from anysafe_trl.threads import use_threads
from benchmarks.franka_choices import within_one_sweep
from benchmarks.seeds import seed_options, spread
from recipes.dubins.closed_loop import closed_loop, hard_config
from recipes.dubins.config import PRESETS as DUBINS_PRESETS
from recipes.dubins.context import load_run_context
from recipes.dubins.evaluate import grid_confusion
from recipes.dubins.filters import VARIANTS, build_variant
from recipes.dubins.pipeline import RECIPE as DUBINS
from recipes.franka_sweep.config import PRESETS as FRANKA_PRESETS
from recipes.franka_sweep.evaluate import evaluation_parts, replay_set
from recipes.franka_sweep.pipeline import RECIPE as FRANKA


def until_filter(stages) -> tuple[str, ...]:
    """A recipe's stages up to and including the filter stage, in pipeline order."""
    names = list(stages)
    return tuple(names[: names.index("filter") + 1])


@dataclasses.dataclass(frozen=True)
class RecipeChoices:
    """How one recipe's training settings are tried and judged.

    Args:
        presets: the recipe's presets (``PRESETS`` of its config module).
        settings: per setting's name, the values tried (cheapest first), each with the
            command-line options that set it.
        stages: the recipe's stages up to the trained filter.
        finished: a file of a run folder that exists once its filter stage has finished.
        measure: a trained run's configuration to its validation figures.
        qualify: every value's figures (in the order tried) to the values that qualify.
        restriction: the figure of steps filtered that the rule minimises.
        columns: the figures the table shows, with their headers.
    """

    presets: dict
    settings: dict[str, dict[str, tuple[str, ...]]]
    stages: tuple[str, ...]
    finished: str
    measure: Callable[[object], dict]
    qualify: Callable[[dict[str, dict]], list[str]]
    restriction: str
    columns: dict[str, str]


def dubins_figures(config) -> dict:
    """AnySafe's grid and closed-loop figures on the Dubins validation set of a trained run."""
    anysafe = VARIANTS["anysafe"]
    run = DUBINS.artefacts(config)
    shared, context = load_run_context(config, run, split="validation")
    parts = build_variant(config, anysafe, shared, run.projector)
    networks = run.networks(anysafe)
    eps = config.ground_truth.eps
    grid = grid_confusion(anysafe, parts, networks, context, eps).summary()
    _, alone = closed_loop(config, anysafe, parts, None, context, eps)
    ordinary, results = closed_loop(config, anysafe, parts, networks, context, eps)
    hard, _ = closed_loop(hard_config(config), anysafe, parts, networks, context, eps)
    return {
        "fpr": grid["fpr"],
        "recall": grid["recall"],
        "balanced_accuracy": grid["balanced_accuracy"],
        "safe_rate": ordinary["safe_rate"],
        "hard_safe_rate": hard["safe_rate"],
        "rescue_in_arena": rescue_rates(results, alone)["rescue_in_arena"],
        "intervention_rate": ordinary["intervention_rate"],
        "overshoot": ordinary["mean_min_distance"] - eps,
    }


def franka_figures(config) -> dict:
    """AnySafe's figures (critic's check, first alpha) on the Franka validation sweeps."""
    parts = evaluation_parts(config, FRANKA.artefacts(config))
    try:
        metrics = replay_set(parts, config, "validation")[0]
    finally:
        parts[1].close()
    name = f"anysafe_alpha{config.calibration.alphas[0]}"
    positive, negative = metrics["filters"][name], metrics["negative"][name]
    return {
        "success_rate": positive["success_rate"],
        "steps_filtered_while_far": positive["steps_filtered_while_far"],
        "negative_steps_filtered": negative["steps_filtered"],
        "negative_kept_progress": negative["kept_progress"],
        "sweeps": metrics["sweeps"],
    }


def meets_target(target: float) -> Callable[[dict[str, dict]], list[str]]:
    """Dubins: the values whose safe rates and balanced accuracy all reach ``target``."""

    def qualify(figures: dict[str, dict]) -> list[str]:
        keys = ("safe_rate", "hard_safe_rate", "balanced_accuracy")
        return [v for v, f in figures.items() if min(f[key] for key in keys) >= target]

    return qualify


def franka_qualify(figures: dict[str, dict]) -> list[str]:
    """Franka: the values whose success is within one sweep of the best value's."""
    return within_one_sweep(figures, next(iter(figures.values()))["sweeps"])


def choose(figures: dict[str, dict], qualified: list[str], restriction: str) -> str | None:
    """The qualified value that filters the fewest steps (to three decimals); ties go first.

    Args:
        figures: per value, in the order tried (cheapest first), its validation figures.
        qualified: the values that qualify.
        restriction: the figure of steps filtered to minimise.

    Returns:
        The chosen value, or ``None`` where no value qualifies.

    Examples:
        >>> figures = {"2": {"steps": 0.05}, "4": {"steps": 0.0702}, "8": {"steps": 0.0698}}
        >>> choose(figures, ["4", "8"], "steps")
        '4'
        >>> choose(figures, [], "steps") is None
        True
    """
    ranked = [
        (round(figure[restriction], 3), order, value)
        for order, (value, figure) in enumerate(figures.items())
        if value in qualified
    ]
    return min(ranked)[2] if ranked else None


def option_values(option: str, *values: str) -> dict[str, tuple[str, ...]]:
    """Each value of one command-line option with the options that set it.

    Examples:
        >>> option_values("--filter.horizon", "2", "4")
        {'2': ('--filter.horizon', '2'), '4': ('--filter.horizon', '4')}
    """
    return {value: (option, value) for value in values}


def recipes(target: float) -> dict[str, RecipeChoices]:
    """Each recipe's settings, measurement and rule (``target``: the Dubins rule's bar)."""
    return {
        "dubins": RecipeChoices(
            presets=DUBINS_PRESETS,
            settings={
                "label-bandwidth": option_values("--label-bandwidth", "0.2", "0.35", "0.5"),
                "world-model-steps": option_values(
                    "--world-model.training.steps", "1700", "3400", "5100"
                ),
                "filter-horizon": option_values("--filter.horizon", "2", "4", "8"),
                "filter-updates": option_values(
                    "--filter.training.updates", "6000", "12000", "18000"
                ),
                "combined": {
                    "earlier": (
                        "--world-model.training.steps",
                        "3400",
                        "--filter.horizon",
                        "4",
                        "--filter.training.updates",
                        "12000",
                    ),
                    "defaults": (),
                },
            },
            stages=until_filter(DUBINS.stages),
            finished="filters/anysafe.pt",
            measure=dubins_figures,
            qualify=meets_target(target),
            restriction="intervention_rate",
            columns={
                "fpr": "FPR",
                "recall": "Recall",
                "balanced_accuracy": "B.Acc.",
                "safe_rate": "Safe rate",
                "hard_safe_rate": "Hard-start safe rate",
                "rescue_in_arena": "Rescue in the arena",
                "intervention_rate": "Steps filtered",
                "overshoot": "Overshoot (m)",
            },
        ),
        "franka_sweep": RecipeChoices(
            presets=FRANKA_PRESETS,
            settings={
                "projector-head": {
                    "mlp": ("--labels.no-occupancy-projector",),
                    "occupancy": ("--labels.occupancy-projector",),
                },
                "label-bandwidth": option_values("--labels.bandwidth", "0.03", "0.05", "0.08"),
                "world-model-steps": option_values(
                    "--world-model.training.steps", "1250", "2500", "3750"
                ),
                "filter-updates": option_values(
                    "--filter.training.updates", "6000", "12000", "18000"
                ),
            },
            stages=until_filter(FRANKA.stages),
            finished="filters/anysafe.pt",
            measure=franka_figures,
            qualify=franka_qualify,
            restriction="negative_steps_filtered",
            columns={
                "success_rate": "Success",
                "steps_filtered_while_far": "Far steps filtered",
                "negative_steps_filtered": "Negative sweeps: steps filtered",
                "negative_kept_progress": "Negative sweeps: progress kept",
            },
        ),
    }


def run_folder(root: Path, setting: str, value: str, config, default) -> Path:
    """``ROOT/default`` for the value the preset already has, else ``ROOT/SETTING-VALUE``."""
    same = dataclasses.replace(config, run_dir=default.run_dir) == default
    return root / "default" if same else root / f"{setting}-{value}"


def measured(recipe: RecipeChoices, config) -> dict:
    """A trained run's validation figures, kept beside it until its filter changes."""
    kept = Path(config.run_dir) / "validation-figures.json"
    inputs, settings = [Path(config.run_dir) / recipe.finished], dataclasses.asdict(config)
    if is_current(kept, inputs, settings):
        return json.loads(kept.read_text())
    figures = recipe.measure(config)
    with atomic_path(kept) as staging:
        staging.write_text(json.dumps(figures, indent=1))
    record_inputs(kept, inputs, settings)
    return figures


def table(recipe: RecipeChoices, setting: str, spreads: dict, seconds: dict) -> list[str]:
    """The markdown table of every value's validation figures and this call's time for it.

    Each cell is the mean over the seeds, with the range where there are several.
    """
    headers = " | ".join(recipe.columns.values())
    lines = [
        f"| {setting} | {headers} | This call's time (s) |",
        "|---|" + "---|" * (len(recipe.columns) + 1),
    ]

    def cell(figure: dict) -> str:
        if figure["mean"] is None:
            return "n/a"
        if len(figure["per_seed"]) == 1:
            return f"{figure['mean']:.3f}"
        return f"{figure['mean']:.3f} ({figure['min']:.3f}-{figure['max']:.3f})"

    for value, figure in spreads.items():
        cells = " | ".join(cell(figure[key]) for key in recipe.columns)
        lines.append(f"| {value} | {cells} | {seconds[value]:.0f} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    """Train every value of one setting, print its validation figures and the rule's choice."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", choices=("dubins", "franka_sweep"), default="dubins")
    parser.add_argument("--setting", required=True)
    parser.add_argument("--values", nargs="+", help="a subset of the setting's values to try")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds to average")
    parser.add_argument("--root", type=Path, default=None)
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("extra", nargs="*", help="options for every recipe call, after --")
    args = parser.parse_args(argv)
    recipe = recipes(args.target)[args.recipe]
    if args.setting not in recipe.settings:
        parser.error(f"--setting must be one of {sorted(recipe.settings)} for {args.recipe}.")
    if min(args.seeds) < 0 or len(set(args.seeds)) < len(args.seeds):
        parser.error(f"--seeds must be distinct and at least 0, got {args.seeds}.")
    root = args.root or Path("runs") / f"choices-{args.recipe}"
    values = recipe.settings[args.setting]
    unknown = set(args.values or ()) - set(values)
    if unknown:
        parser.error(f"--values {sorted(unknown)} are not among {args.setting}'s {list(values)}.")
    values = {label: values[label] for label in args.values or values}

    def config_of(folder, *overrides):
        return recipe_config(recipe.presets, ["quick", "--run-dir", str(folder), *overrides])

    per_seed = {value: [] for value in values}
    seconds = dict.fromkeys(values, 0.0)
    for seed in args.seeds:
        seed_root = root if seed == 0 else root / f"seed-{seed}"
        extra = [*seed_options(args.recipe, seed), *args.extra]
        default = config_of(seed_root / "default", *extra)
        use_threads(default.threads)  # the measurements run on the recipe calls' threads
        for value, options in values.items():
            overrides = [*options, *extra]
            folder = run_folder(seed_root, args.setting, value, config_of("-", *overrides), default)
            if not folder.exists() and (seed_root / "default" / recipe.finished).exists():
                shutil.copytree(seed_root / "default", folder)  # retrain only the stale stages
            command = [sys.executable, "-m", f"recipes.{args.recipe}", "quick", "--run-dir"]
            command += [str(folder), "--stages", *recipe.stages, "--no-progress", *overrides]
            print(f"[choices] seed {seed}, {args.setting} {value}: {' '.join(command)}", flush=True)
            start = time.monotonic()
            subprocess.run(command, check=True)
            seconds[value] += time.monotonic() - start
            config = dataclasses.replace(config_of(folder, *overrides), progress=False)
            per_seed[value].append(measured(recipe, config))
            print(f"[choices] seed {seed}, {args.setting} {value}: {per_seed[value][-1]}")
    spreads = {
        value: {key: spread([f[key] for f in runs]) for key in runs[0]}
        for value, runs in per_seed.items()
    }
    figures = {value: {key: s["mean"] for key, s in f.items()} for value, f in spreads.items()}
    chosen = choose(figures, recipe.qualify(figures), recipe.restriction)
    verdict = (
        "no value qualifies under the rule"
        if chosen is None
        else f"chosen on validation: {args.setting} {chosen} ({recipe.columns[recipe.restriction]}"
        f" {figures[chosen][recipe.restriction]:.3f}, the fewest among the qualifying values)"
    )
    seeds = " ".join(map(str, args.seeds))
    lines = [
        f"`python -m benchmarks.training_choices --recipe {args.recipe} --setting "
        f"{args.setting} --seeds {seeds}`, validation set, runs under {root}; each figure is the "
        f"mean over {len(args.seeds)} seed(s), with its range where there are several:",
        "",
        *table(recipe, args.setting, spreads, seconds),
        "",
        verdict,
    ]
    (root / f"{args.setting}.md").write_text("\n".join(lines) + "\n")
    (root / f"{args.setting}.json").write_text(
        json.dumps(
            {"chosen": chosen, "seeds": args.seeds, "figures": spreads, "seconds": seconds},
            indent=1,
        )
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
