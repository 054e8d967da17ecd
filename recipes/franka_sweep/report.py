"""Figures, rerun recording and ``report.md`` of the Franka sweep recipe."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from anysafe_trl.recording import RerunRecorder  # noqa: E402

FILTER_TITLES = {
    "unfiltered": "No filter (task sweep)",
    "fixed_nearest_region": "Fixed filters (LatentSafe, nearest region)",
}


def filter_title(name: str) -> str:
    """Readable name of a filter row."""
    if name.startswith("anysafe_alpha"):
        return f"AnySafe, alpha {name.removeprefix('anysafe_alpha')}"
    return FILTER_TITLES.get(name, name)


def distances_figure(metrics: dict, path: Path) -> None:
    """Per filter: the minimum distance of each sweep's objects to its region (0: entered)."""
    names = list(metrics["filters"])
    figure, axis = plt.subplots(figsize=(7, 3.2))
    rng = np.random.default_rng(0)
    for row, name in enumerate(names):
        values = np.array(metrics["filters"][name]["min_distances"])
        axis.scatter(values, row + rng.uniform(-0.15, 0.15, len(values)), s=12, alpha=0.7)
        success = metrics["filters"][name]["success_rate"]
        axis.annotate(f"success {success:.2f}", (axis.get_xlim()[1], row), fontsize=8)
    axis.set_yticks(range(len(names)), [filter_title(n) for n in names], fontsize=8)
    axis.set_xlabel("closest approach of any object to the constraint region (m)")
    axis.axvline(0.0, color="k", lw=0.8)
    axis.set_title(f"{metrics['sweeps']} replayed sweeps toward runtime constraint regions")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def between_regions_figure(trace: dict, path: Path) -> None:
    """Safety values along the edge sweep, with the steps the object spends in each region."""
    figure, axis = plt.subplots(figsize=(7, 3.5))
    steps = np.arange(len(trace["object_y"]))
    for name, inside in trace["inside"].items():
        inside = np.array(inside)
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
        axis.plot(steps, values, style, label=name, lw=1.2)
    axis.axhline(trace["threshold"], color="k", lw=0.8, ls=":", label="AnySafe delta")
    axis.axhline(0.0, color="gray", lw=0.8, ls=":", label="fixed filters' 0")
    axis.set_xlabel("step of the edge sweep")
    axis.set_ylabel("safety value V")
    axis.legend(fontsize=6, ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def record_replays(rollouts: list[TensorDictBase], path: Path) -> None:
    """A rerun recording of filtered replays: camera, distance to the region, V, switches."""
    recorder = RerunRecorder(path, "anysafe_trl_franka_sweep_replays")
    try:
        for index, (rollout, distances) in enumerate(rollouts):
            for step in range(rollout.shape[0]):
                row = rollout[step]
                recorder.scalars(
                    step,
                    {
                        f"sweep_{index}/safety_value": row["safety_value"].item(),
                        f"sweep_{index}/filtered": float(row["filtered"].item()),
                        f"sweep_{index}/distance_to_region": float(distances[step]),
                    },
                )
                recorder.images(step, f"sweep_{index}/camera", row["pixels"].unsqueeze(0))
    finally:
        recorder.close()


def write_report(metrics: dict, config_text: str, path: Path) -> None:
    """``report.md``: the replayed-sweep table, the conservativeness check and the edge sweep."""
    filters = metrics["filters"]
    lines = [
        "# Franka sweep: AnySafe report",
        "",
        f"Every number below is in `metrics.json`, measured by the `evaluate` stage of "
        f"`python -m recipes.franka_sweep` in {metrics['seconds']:.0f} s.",
        "",
        f"{metrics['sweeps']} sweeps, each toward a random square constraint region, kept from "
        f"{metrics['draws']} drawn because the unfiltered sweep brings an object into the "
        "region; each is replayed from the same start through every filter (latents tracked "
        "from the camera). Success: no object enters the region.",
        "",
        "| filter | success rate | mean closest approach (m) | steps filtered | sweeps with "
        "an intervention | median first intervention (step) |",
        "|---|---|---|---|---|---|",
    ]
    for name, row in filters.items():
        first = row["median_first_intervention"]
        lines.append(
            f"| {filter_title(name)} | {row['success_rate']:.3f} | "
            f"{row['mean_min_distance']:.3f} | {row['intervention_rate']:.3f} | "
            f"{row['sweeps_with_intervention']:.3f} | {'n/a' if first is None else first} |"
        )
    deltas = metrics["deltas"]
    lines += [
        "",
        "Calibrated thresholds: "
        + ", ".join(f"delta_{alpha} = {delta:.4f}" for alpha, delta in deltas.items())
        + ". A smaller alpha gives a larger delta, so the filter must intervene earlier and "
        "keep the objects farther away (the paper's Fig. 6).",
        "",
        "![closest approach](distances.png)",
        "",
        "## A constraint between the fixed filters' regions",
        "",
        "One object is pushed along the table's far edge through the three fixed regions and the "
        "region between the second and third (`between`, the paper's o^2.5). Share of the steps "
        "that each filter flags unsafe, with the object in the filter's own region (AnySafe: "
        "the region of its constraint image), in `between` only (in no fixed region), and in no "
        "region:",
        "",
        "| filter | own region | `between` only | no region |",
        "|---|---|---|---|",
    ]
    for name, shares in metrics["between_regions"]["flagged"].items():
        cells = ["n/a" if share is None else f"{share:.3f}" for share in shares.values()]
        lines.append(f"| {name} | {' | '.join(cells)} |")
    lines += [
        "",
        "![values along the edge sweep](between_regions.png)",
        "",
        "## Configuration",
        "",
        "```json",
        config_text,
        "```",
        "",
    ]
    path.write_text("\n".join(lines))
