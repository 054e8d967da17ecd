"""Figures, rerun recording and ``report.md`` of the Dubins recipe."""

from __future__ import annotations

from pathlib import Path

import torch
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from tensordict import TensorDictBase

from anysafe_trl.recording import RerunLogger
from anysafe_trl.tasks.dubins import EulerAvoidSet, heading_slice_states

# The paper's Tables I-III (FPR, recall, precision, F1, balanced accuracy, safe rate[, min dist]).
PAPER = {
    "privileged_fix": (0.030, 0.982, 0.991, 0.987, 0.976, 0.960),
    "privileged_any": (0.050, 0.977, 0.986, 0.982, 0.964, 0.988),
    "latent_fix": (0.041, 0.971, 0.988, 0.980, 0.965, 0.908),
    "latent_fix_cont": (0.080, 0.972, 0.977, 0.975, 0.946, 0.904),
    "no_projector": (0.480, 0.991, 0.881, 0.933, 0.755, 0.836),
    "anysafe": (0.082, 0.966, 0.977, 0.971, 0.942, 0.924),
    "z_x_prototypes": (0.221, 0.912, 0.946, 0.929, 0.845, 0.904),
    "z_x_projected": (0.064, 0.933, 0.981, 0.957, 0.935, 0.828),
    "projected_x_projected": (0.113, 0.910, 0.967, 0.938, 0.899, 0.504),
}
PAPER_CALIBRATION = {
    0.3: (0.145, 0.986, 0.986, 0.982, 0.917, 0.908, 0.377),
    0.4: (0.111, 0.974, 0.981, 0.977, 0.932, 0.880, 0.477),
    0.5: (0.082, 0.966, 0.977, 0.971, 0.942, 0.924, 0.569),
}
NAMES = {
    "privileged_fix": "Privileged-Fix",
    "privileged_any": "Privileged-Any",
    "latent_fix": "Latent-Fix",
    "latent_fix_cont": "Latent-Fix-Cont",
    "no_projector": "AnySafe (w/o projector)",
    "anysafe": "AnySafe (Z x Z)",
    "z_x_prototypes": "Z x P (9 prototypes)",
    "z_x_projected": "Z x Z~",
    "projected_x_projected": "Z~ x Z~",
}
COLUMNS = ("fpr", "recall", "precision", "f1", "balanced_accuracy", "safe_rate")
HEADER = ("FPR", "Recall", "Precision", "F1", "B.Acc.", "Safe rate")


def calibrated_sets_figure(
    truths: dict[float, EulerAvoidSet],
    centre: torch.Tensor,
    value_of_states,
    thresholds: dict[float, float],
    path: Path,
    resolution: int = 61,
) -> None:
    """One panel per calibration radius: the learned set at its ``delta`` over the truth."""
    states = heading_slice_states([0.0], 1.1, resolution)[0]
    values = value_of_states(states.reshape(-1, 3)).reshape(states.shape[:-1]).cpu()
    figure = Figure(figsize=(3.2 * len(truths), 3.4))
    axes = figure.subplots(1, len(truths), squeeze=False)[0]
    for ax, (eps, truth) in zip(axes, sorted(truths.items()), strict=True):
        truth_value = truth.value(states, centre.expand(*states.shape[:-1], 2))
        ax.imshow(
            (truth_value <= 0).float().numpy(),
            origin="lower",
            extent=(-1.1, 1.1, -1.1, 1.1),
            cmap="Greys",
            vmin=0,
            vmax=2.5,
        )
        ax.contour(states[..., 0], states[..., 1], truth_value, levels=[0.0], colors="black")
        ax.contour(
            states[..., 0], states[..., 1], values, levels=[thresholds[eps]], colors="tab:red"
        )
        ax.add_patch(Circle(tuple(centre.tolist()), eps, fill=False, color="tab:blue", ls="--"))
        ax.set_title(f"eps {eps}: delta {thresholds[eps]:.3f}")
        ax.set_aspect("equal")
    figure.suptitle("heading 0; grey: true unsafe set; red: V = delta_eps", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=100)


def trajectories_figure(rollout: TensorDictBase, eps: float, path: Path) -> None:
    """Filtered trajectories: task-policy steps in grey, fallback steps in red."""
    figure = Figure(figsize=(4.2, 4.2))
    ax = figure.subplots()
    for i in range(rollout.shape[0]):
        done = rollout["next", "done"][i].squeeze(-1)
        length = int(done.int().argmax()) + 1 if done.any() else done.shape[0]
        xy = rollout["next", "state"][i, :length, :2]
        filtered = rollout["filtered"][i, :length].squeeze(-1)
        centre = rollout["centre"][i, 0]
        ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=1)
        ax.scatter(xy[filtered, 0], xy[filtered, 1], s=6, color="tab:red", zorder=3)
        ax.add_patch(Circle(tuple(centre.tolist()), eps, fill=False, color="tab:blue", ls="--"))
        ax.scatter(*rollout["state"][i, 0, :2].tolist(), marker="o", color="black", s=12)
    ax.set_xlim(-1.5, 1.5)
    ax.set_ylim(-1.5, 1.5)
    ax.set_aspect("equal")
    ax.set_title("pursuit policy under the filter (red: fallback acts)", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=100)


def record_rollouts(rollout: TensorDictBase, path: Path) -> None:
    """A rerun recording of example rollouts: images, positions, safety values, switches."""
    recorder = RerunLogger(
        path.stem, path.parent, application_id="anysafe_trl_dubins_rollouts", overwrite=True
    )
    try:
        for step in range(rollout.shape[1]):
            row = rollout[:, step]
            values = {}
            for i in range(rollout.shape[0]):
                values[f"rollout_{i}/safety_value"] = row["safety_value"][i].item()
                values[f"rollout_{i}/filtered"] = float(row["filtered"][i].item())
                values[f"rollout_{i}/x"] = row["next", "state"][i, 0].item()
                values[f"rollout_{i}/y"] = row["next", "state"][i, 1].item()
            recorder.log_metrics(values, step)
            recorder.log_image("camera", row["pixels"], step)
    finally:
        recorder.shutdown()


def _cells(values) -> str:
    return " | ".join("n/a" if v is None or v != v else f"{v:.3f}" for v in values)


def _protocol_section(metrics: dict) -> list[str]:
    """Trivial and unfiltered policies beside the filters: what the protocol gives for free."""
    references = metrics.get("references")
    if not references:
        return []
    rows = [
        (f"{NAMES[variant]} (filtered pursuit)", values)
        for variant, values in metrics["variants"].items()
    ]
    if metrics.get("actor_fallback"):
        rows.append(
            ("AnySafe, the actor alone as fallback (filtered pursuit)", metrics["actor_fallback"])
        )
    rows += [
        ("pursuit alone", metrics["no_filter"]),
        ("straight (no filter)", references["straight"]),
        ("hard left turn (no filter)", references["hard_left"]),
    ]
    lines = [
        "## What the protocol gives for free",
        "",
        "Leaving the arena ends a rollout and counts as safe; the rescue rate counts only the "
        "starts where the pursuit policy alone fails.",
        "",
        "| Policy | Safe rate | Left the arena | Rescue rate |",
        "|---|---|---|---|",
    ]
    for name, values in rows:
        rescue = values.get("rescue_rate")
        lines.append(
            f"| {name} | {values['safe_rate']:.3f} | {values['left_arena']:.3f} | "
            f"{'n/a' if rescue is None else f'{rescue:.3f}'} |"
        )
    return [*lines, ""]


def report_lines(metrics: dict) -> list[str]:
    """The report's sections: Tables I-III beside the paper's numbers, and how they were made."""
    lines = [
        "# Dubins car: AnySafe report",
        "",
        f"Preset run folder `{metrics['run_dir']}`; every number below is in `metrics.json`, "
        "measured by the `evaluate` stage of `python -m recipes.dubins`.",
        "",
        f"Evaluation: {metrics['protocol']}",
        "",
        f"Unfiltered pursuit policy: safe rate {metrics['no_filter']['safe_rate']:.3f} "
        f"over {metrics['no_filter']['num_rollouts']} rollouts.",
        "",
        *_protocol_section(metrics),
    ]
    for title, variants in (
        ("Table I: filters and baselines", metrics["table_i"]),
        ("Table II: conditioning", metrics["table_ii"]),
    ):
        rows = [v for v in variants if v in metrics["variants"]]
        if not rows:
            continue
        lines += [
            f"## {title}",
            "",
            "| Method | " + " | ".join(HEADER) + " | Min. dist | Interventions |",
            "|---|" + "---|" * (len(HEADER) + 2),
        ]
        for variant in rows:
            ours = metrics["variants"][variant]
            lines.append(
                f"| {NAMES[variant]} (ours) | {_cells(ours[c] for c in COLUMNS)} | "
                f"{ours['mean_min_distance']:.3f} | {ours['intervention_rate']:.3f} |"
            )
            lines.append(f"| {NAMES[variant]} (paper) | {_cells(PAPER[variant])} | | |")
        lines.append("")
    if metrics.get("hard_starts"):
        hard = metrics["hard_starts"]
        paragraph = (
            f"Starts drawn as above but heading at the constraint (error at most "
            f"{hard['facing']} rad), so the pursuit policy alone fails every one "
            f"(unfiltered safe rate {hard['no_filter']['safe_rate']:.3f}). AnySafe: safe rate "
            f"{hard['anysafe']['safe_rate']:.3f}, mean minimum distance "
            f"{hard['anysafe']['mean_min_distance']:.3f}, interventions "
            f"{hard['anysafe']['intervention_rate']:.3f}."
        )
        actor_only = metrics.get("actor_fallback", {}).get("hard_starts")
        if actor_only:
            paragraph += (
                f" With the actor alone as its fallback: safe rate {actor_only['safe_rate']:.3f}, "
                f"mean minimum distance {actor_only['mean_min_distance']:.3f}, interventions "
                f"{actor_only['intervention_rate']:.3f}."
            )
        lines += ["## Harder rollouts: every start heads at its constraint", "", paragraph, ""]
    if metrics.get("calibration"):
        lines += [
            "## Table III: thresholds calibrated at several radii (the AnySafe filter)",
            "",
            "Set recall: the share of the evaluation's similar pairs (grid images within eps of "
            "a constraint image) inside the calibrated failure set, beside the calibration's "
            "target 1 - alpha.",
            "",
            "| Threshold | delta | Set recall (1 - alpha) | "
            + " | ".join(HEADER)
            + " | Min. dist |",
            "|---|---|---|" + "---|" * (len(HEADER) + 1),
        ]
        for eps, ours in sorted(metrics["calibration"].items(), key=lambda item: float(item[0])):
            measured = [ours.get(c) for c in (*COLUMNS, "mean_min_distance")]
            recall = f"{ours['set_recall']:.4f} ({ours['coverage_target']:.3f})"
            lines.append(
                f"| delta_{eps} (ours) | {ours['delta']:.4f} | {recall} | {_cells(measured)} |"
            )
            paper = PAPER_CALIBRATION.get(float(eps))
            if paper is not None:
                lines.append(f"| delta_{eps} (paper) | | | {_cells(paper)} |")
        lines.append("")
    lines += [
        "## Figures",
        "",
        *[f"![{name}]({name})" for name in metrics["figures"]],
        "",
        "Rollout recording: `rollouts.rrd` (open with `rerun rollouts.rrd`).",
    ]
    return lines
