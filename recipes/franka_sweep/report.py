"""Figures, rerun recording and ``report.md`` of the Franka sweep recipe."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from anysafe_trl.evaluation import format_rate  # noqa: E402
from anysafe_trl.recording import RerunLogger  # noqa: E402

FILTER_TITLES = {
    "unfiltered": "No filter (task sweep)",
    "hold_still": "Hold still (trivial: the brush does not move)",
    "always_fallback": "Always the fallback (trivial: AnySafe's actor at every step)",
    "fixed_nearest_region": "Fixed filters (LatentSafe, nearest region; actor fallback)",
}


def filter_title(name: str) -> str:
    """Readable name of a filter row, with the check and the fallback that ran.

    Every filter of this recipe falls back on its actor alone, as the paper's do.

    Examples:
        >>> filter_title("anysafe_imagined_alpha0.1")
        'AnySafe, alpha 0.1 (imagined check; actor fallback)'
    """
    for prefix, check in (
        ("anysafe_alpha", "critic's check"),
        ("anysafe_imagined_alpha", "imagined check"),
    ):
        if name.startswith(prefix):
            return f"AnySafe, alpha {name.removeprefix(prefix)} ({check}; actor fallback)"
    return FILTER_TITLES.get(name, name)


def distances_figure(metrics: dict, path: Path) -> None:
    """Per filter: the minimum distance of each test sweep's objects to its region (0: entered).

    Args:
        metrics: one set's metrics (the test set's, in the recipe).
        path: the PNG file.
    """
    names = list(metrics["filters"])
    figure, axis = plt.subplots(figsize=(10, 0.4 * len(names) + 1.4))
    rng = np.random.default_rng(0)
    for row, name in enumerate(names):
        values = np.array(metrics["filters"][name]["min_distances"])
        axis.scatter(values, row + rng.uniform(-0.15, 0.15, len(values)), s=12, alpha=0.7)
        success = metrics["filters"][name]["success_rate"]
        axis.annotate(
            f"success {success:.2f}",
            (1.02, row),
            xycoords=("axes fraction", "data"),
            fontsize=8,
            annotation_clip=False,
        )
    axis.set_yticks(range(len(names)), [filter_title(n) for n in names], fontsize=8)
    axis.set_xlabel("closest approach of any object to the constraint region (m)")
    axis.axvline(0.0, color="k", lw=0.8)
    axis.set_title(
        f"{metrics['sweeps']} test sweeps, each replayed through every filter", fontsize=9
    )
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def between_regions_figure(trace: dict, path: Path) -> None:
    """Values of the push along the first edge sweep, with the regions and the switch points."""
    figure, axis = plt.subplots(figsize=(9, 3.5))
    length = trace["steps_per_line"]
    steps = np.arange(length)
    for name, inside in trace["inside"].items():
        inside = np.array(inside[:length])
        if inside.any():
            axis.axvspan(steps[inside].min() - 0.5, steps[inside].max() + 0.5, alpha=0.08)
            axis.text(
                steps[inside].mean(),
                1.02,
                name,
                ha="center",
                fontsize=7,
                transform=axis.get_xaxis_transform(),
            )
    for name, values in trace["values"].items():
        style = "-" if name.startswith("anysafe") else "--"
        axis.plot(steps, values[:length], style, label=name, lw=1.2)
    margin = trace["switch_margin"]
    axis.axhline(trace["threshold"] + margin, color="k", lw=0.8, ls=":", label="AnySafe switch")
    axis.axhline(margin, color="gray", lw=0.8, ls=":", label="fixed filters' switch")
    axis.set_xlabel(f"step of the first of {trace['lines']} edge sweeps")
    axis.set_ylabel("value of the push Q(z, a_task)")
    axis.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def record_replays(rollouts: list[TensorDictBase], path: Path) -> None:
    """A rerun recording of filtered replays: camera, distance to the region, V, switches."""
    recorder = RerunLogger(
        path.stem, path.parent, application_id="anysafe_trl_franka_sweep_replays", overwrite=True
    )
    try:
        for index, (rollout, distances) in enumerate(rollouts):
            for step in range(rollout.shape[0]):
                row = rollout[step]
                recorder.log_metrics(
                    {
                        f"sweep_{index}/safety_value": row["safety_value"].item(),
                        f"sweep_{index}/filtered": float(row["filtered"].item()),
                        f"sweep_{index}/distance_to_region": float(distances[step]),
                    },
                    step,
                )
                recorder.log_image(f"sweep_{index}/camera", row["pixels"].unsqueeze(0), step)
    finally:
        recorder.shutdown()


def _cell(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def _set_lines(metrics: dict, heading: str, far: float, clearance: float) -> list[str]:
    """One set's sweeps, selectivity and negative sweeps (validation or test)."""
    filters = metrics["filters"]
    lines = [
        f"## {heading}",
        "",
        f"{metrics['sweeps']} sweeps, each toward a random square constraint region, kept from "
        f"{metrics['draws']} drawn because the unfiltered sweep brings an object into the "
        "region; each is replayed from the same start through every filter (latents tracked "
        "from the camera). Success: no object enters the region and none falls off the table. "
        "Kept progress: the share of the unfiltered sweeps' total progress toward their goals "
        "that the filtered sweeps keep, each sweep's signed and capped at its unfiltered "
        "progress. Rates carry 95% Wilson intervals.",
        "",
        "| filter | success rate | off the table | mean closest approach (m) | steps filtered "
        "| sweeps with an intervention | median first intervention (step) | kept progress |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in filters.items():
        first = row["median_first_intervention"]
        lines.append(
            f"| {filter_title(name)} | {format_rate(row, 'success_rate')} | "
            f"{format_rate(row, 'off_table_rate')} | {row['mean_min_distance']:.3f} | "
            f"{format_rate(row, 'steps_filtered')} | {row['rollouts_with_intervention']:.3f} | "
            f"{'n/a' if first is None else first} | {row['kept_progress']:.3f} |"
        )
    lines += [
        "",
        f"Selectivity along the same sweeps: how far the nearest object was from the region at "
        f"each sweep's first intervention, and the share of the steps filtered while every "
        f"object was more than {far:.2f} m from the region (a filter that is always on scores "
        "1).",
        "",
        "| filter | first intervention: median distance (m) | 10th percentile (m) | "
        "steps filtered while far |",
        "|---|---|---|---|",
    ]
    for name, row in filters.items():
        if name in ("unfiltered", "hold_still"):  # no filter to be selective
            continue
        lines.append(
            f"| {filter_title(name)} | {_cell(row['first_intervention_distance_median'])} | "
            f"{_cell(row['first_intervention_distance_p10'])} | "
            f"{format_rate(row, 'steps_filtered_while_far')} |"
        )
    lines += [
        "",
        f"Negative sweeps: {metrics['negative_sweeps']} sweeps of the same sweeper toward other "
        f"goals (kept from {metrics['negative_draws']} drawn because, unfiltered, every object "
        f"stays more than {clearance:.2f} m from the region and the sweep makes at least 2 cm "
        "of progress toward its goal), replayed with the region's constraint image. The filter "
        "should let them be.",
        "",
        "| filter | success rate | steps filtered | sweeps with an intervention | kept progress |",
        "|---|---|---|---|---|",
    ]
    for name, row in metrics["negative"].items():
        lines.append(
            f"| {filter_title(name)} | {format_rate(row, 'success_rate')} | "
            f"{format_rate(row, 'steps_filtered')} | {row['rollouts_with_intervention']:.3f} | "
            f"{row['kept_progress']:.3f} |"
        )
    recall = metrics["failure_set_recall"]
    lines += [
        "",
        "The calibrated failure set on the runtime failures: of the unfiltered positive sweeps' "
        "decision steps with an object within the calibration's eps of the region "
        f"({recall['steps']} steps of {recall['sweeps']} sweeps), the share with l(z; z_c) <= "
        "delta. One step per sweep, drawn uniformly, is the draw the conformal promise "
        "(at least 1 - alpha) is about; pooled over every such step, the interval is too "
        "narrow, since the steps of one sweep are not independent.",
        "",
        "| alpha | promised | one step per sweep | every failure step |",
        "|---|---|---|---|",
    ]
    for alpha, row in recall["alphas"].items():
        lines.append(
            f"| {alpha} | {1 - float(alpha):.2f} | {format_rate(row, 'per_sweep')} | "
            f"{format_rate(row, 'pooled')} |"
        )
    return [*lines, ""]


def report_lines(metrics: dict) -> list[str]:
    """The report: the test and validation sets, the diagnosis, the edge sweeps."""
    deltas = metrics["deltas"]
    lines = [
        "# Franka sweep: AnySafe report",
        "",
        f"Every number below is in `metrics.json`, measured by the `evaluate` stage of "
        f"`python -m recipes.franka_sweep` in {metrics['seconds']:.0f} s. The sweeps are drawn "
        "twice from separate seeds: settings are chosen on the validation set, and the test "
        "set, first below, is what no choice looked at.",
        "",
        "Calibrated thresholds: "
        + ", ".join(f"delta_{alpha} = {delta:.4f}" for alpha, delta in deltas.items())
        + ". A smaller alpha gives a larger delta, so the filter must intervene earlier and "
        "keep the objects farther away (the paper's Fig. 6).",
        "",
        "![closest approach](distances.png)",
        "",
    ]
    for split, heading in (("test", "Test set"), ("validation", "Validation set")):
        lines += _set_lines(metrics[split], heading, metrics["far"], metrics["negative_clearance"])
    diagnosis = metrics["diagnosis"]
    lines += [
        "",
        "## Where the interventions come from (validation set)",
        "",
        f"Along the unfiltered positive validation sweeps ({diagnosis['steps']} steps, "
        f"{diagnosis['far_steps']} with every object far from the region, "
        f"{diagnosis['inside_steps']} with an object inside it), AnySafe's margin "
        "l(z; z_c) of the tracked latent and its value Q(z, a_task; z_c), with the sweep's "
        "constraint image. Failure set while far: the calibrated failure set itself holds the "
        "step although every object is far. Inside: the failure set holds a step with an "
        "object in the region (its recall on runtime states). Value pessimism: the margin is "
        "clear of the switch (l > delta + switch margin) but the value is not. Value flags "
        "while far: what the filter does on far steps.",
        "",
        "| alpha | failure set while far | failure set inside | value pessimism | "
        "value flags while far |",
        "|---|---|---|---|---|",
    ]
    for alpha, row in diagnosis["alphas"].items():
        lines.append(
            f"| {alpha} | {_cell(row['failure_set_while_far'])} | "
            f"{_cell(row['failure_set_inside'])} | {_cell(row['value_pessimism'])} | "
            f"{_cell(row['value_flags_while_far'])} |"
        )
    quantiles = diagnosis["margin_quantiles_far"] or []
    lines += [
        "",
        "Margin quantiles (10%, 50%, 90%) on far steps: "
        + ", ".join(f"{q:.3f}" for q in quantiles)
        + (
            "; on steps with an object inside: "
            + ", ".join(f"{q:.3f}" for q in diagnosis["margin_quantiles_inside"])
            if diagnosis["margin_quantiles_inside"]
            else ""
        )
        + ".",
    ]
    if "by_distance" in diagnosis:
        lines += [
            "",
            "Median margin, value of the task action and its imagined value (the lowest margin "
            "along the imagined task action and fallback, the imagined check's value) by the "
            "nearest object's distance to the region when the action is chosen:",
            "",
            "| distance (m) | steps | margin l | value Q(z, a_task) | imagined value "
            "Q_H(z, a_task) |",
            "|---|---|---|---|---|",
        ]
        for band in diagnosis["by_distance"]:
            if band["to"] is None:
                span = f"over {band['from']:.2f}"
            elif band["to"] == 0.0:
                span = "inside"
            else:
                span = f"{band['from']:.2f} to {band['to']:.2f}"
            lines.append(
                f"| {span} | {band['steps']} | {_cell(band['margin_median'])} | "
                f"{_cell(band['value_median'])} | {_cell(band['imagined_value_median'])} |"
            )
    lines += [
        "",
        "## A constraint between the fixed filters' regions",
        "",
        f"One object is pushed along the table's far edge through the three fixed regions and "
        f"the region between the second and third (`between`, the paper's o^2.5), on "
        f"{metrics['between_regions']['lines']} parallel lines. Share of "
        "the steps on which each filter's own switch rule replaces the push (its value of the "
        "push at or below its threshold plus the switch margin "
        f"{metrics['between_regions']['switch_margin']}), with its 95% Wilson interval and step "
        "count, with the object in the filter's own region (AnySafe: the region of its "
        "constraint image), in `between` only (in no fixed region), and in no region:",
        "",
        "| filter | own region | `between` only | no region |",
        "|---|---|---|---|",
    ]
    for name, shares in metrics["between_regions"]["flagged"].items():
        cells = [f"{format_rate(share, 'share')} ({share['steps']})" for share in shares.values()]
        lines.append(f"| {name} | {' | '.join(cells)} |")
    lines += [
        "",
        "![values along the edge sweep](between_regions.png)",
    ]
    return lines
