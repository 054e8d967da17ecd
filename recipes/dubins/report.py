"""Figures, rerun recording and ``report.md`` of the Dubins recipe."""

from __future__ import annotations

from pathlib import Path

import torch
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from tensordict import TensorDictBase

from anysafe_trl.evaluation import format_rate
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
# What the paper's rows ran that this library's do not (METHOD.md section 2).
PAPER_SETUP = "distance label, 128 px, larger world model, GPU"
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
        start_x, start_y = rollout["state"][i, 0, :2].tolist()
        ax.scatter(start_x, start_y, marker="o", color="black", s=12)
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


def _rates(block: dict, names) -> str:
    return " | ".join(format_rate(block, name) for name in names)


def _protocol_section(metrics: dict) -> list[str]:
    """Trivial and unfiltered policies and the oracle beside the filters.

    What the protocol gives for free, and what is possible.
    """
    rows = [
        (f"{NAMES[variant]}, fallback {values['fallback']} (filtered pursuit)", values)
        for variant, values in metrics["variants"].items()
    ]
    if metrics.get("actor_fallback"):
        rows.append(
            (
                f"AnySafe, fallback {metrics['actor_fallback']['fallback']} (filtered pursuit)",
                metrics["actor_fallback"],
            )
        )
    rows += [
        ("ground-truth oracle (least restrictive, exact value)", metrics["oracle"]),
        ("pursuit alone", metrics["no_filter"]),
        ("straight (no filter)", metrics["references"]["straight"]),
        ("hard left turn (no filter)", metrics["references"]["hard_left"]),
    ]
    hard = metrics.get("hard_starts")
    if hard:
        rows.append(("hard starts: AnySafe", hard["anysafe"]))
        if metrics.get("actor_fallback", {}).get("hard_starts"):
            fallback = metrics["actor_fallback"]["fallback"]
            rows.append(
                (
                    f"hard starts: AnySafe, fallback {fallback}",
                    metrics["actor_fallback"]["hard_starts"],
                )
            )
        rows += [
            ("hard starts: oracle", hard["oracle"]),
            ("hard starts: pursuit alone", hard["no_filter"]),
        ]
    names = ("safe_rate", "left_arena", "rescue_rate", "rescue_in_arena", "intervention_rate")
    lines = [
        "## What the protocol gives for free, and what is possible",
        "",
        "Leaving the arena ends a rollout and counts as safe; the rescue rate counts only the "
        "starts where the pursuit policy alone fails, and the rescue in the arena only those "
        "rollouts kept safe that also stayed in the arena. The oracle filters the pursuit with "
        "the exact avoid value on the car's state: its steps filtered are the floor for any "
        "safe filter's. Each rate has its 95% Wilson interval.",
        "",
        "| Policy | Safe rate | Left the arena | Rescue rate | Rescue in the arena | "
        "Steps filtered | Min. dist - eps |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, values in rows:
        overshoot = values["mean_min_distance"] - metrics["eps"]
        lines.append(f"| {name} | {_rates(values, names)} | {overshoot:.3f} |")
    return [*lines, ""]


def _set_sections(metrics: dict, heading: str) -> list[str]:
    """Tables I-III and the references of one set of episodes (validation or test)."""
    lines = [
        f"# {heading}",
        "",
        f"Unfiltered pursuit policy: safe rate {format_rate(metrics['no_filter'], 'safe_rate')} "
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
            "The grid columns read V(z) = Q(z, pi(z)), the actor's value; FPR, recall and the "
            "safe rate carry 95% Wilson intervals (the grid's states are not independent, so "
            "its intervals are narrower than the spread over constraints and seeds).",
            "",
            "| Method | " + " | ".join(HEADER) + " | Min. dist | Steps filtered |",
            "|---|" + "---|" * (len(HEADER) + 2),
        ]
        for variant in rows:
            ours = metrics["variants"][variant]
            lines.append(
                f"| {NAMES[variant]}, fallback {ours['fallback']} (ours) | "
                f"{_rates(ours, COLUMNS)} | {ours['mean_min_distance']:.3f} | "
                f"{format_rate(ours, 'intervention_rate')} |"
            )
            lines.append(
                f"| {NAMES[variant]}, fallback actor (paper: {PAPER_SETUP}) | "
                f"{_cells(PAPER[variant])} | | |"
            )
        deployed = [v for v in rows if "deployed_grid" in metrics["variants"][v]]
        if deployed:
            lines += [
                "",
                "The same grid scored with the value of the deployed fallback's action (the "
                "critic's maximum over the actor's action and the candidates), so that FPR and "
                "recall describe the filter that runs:",
                "",
                "| Method | FPR | Recall | Precision | F1 | B.Acc. |",
                "|---|---|---|---|---|---|",
            ]
            for variant in deployed:
                grid = metrics["variants"][variant]["deployed_grid"]
                lines.append(
                    f"| {NAMES[variant]}, fallback {metrics['variants'][variant]['fallback']} | "
                    f"{_rates(grid, ('fpr', 'recall', 'precision'))} | "
                    f"{_cells((grid['f1'], grid['balanced_accuracy']))} |"
                )
        lines.append("")
    if metrics.get("calibration"):
        lines += [
            "## Table III: thresholds calibrated at several radii (the AnySafe filter)",
            "",
            "Set recall: the share of the set's similar pairs (grid images within eps of a "
            "constraint image) inside the calibrated failure set, beside the calibration's "
            "target 1 - alpha. Overshoot: the mean minimum distance minus eps, beside the "
            "ground-truth oracle's on the same starts; a smaller overshoot at the same safe "
            "rate is a less restrictive filter.",
            "",
            "| Threshold | delta | Set recall (1 - alpha) | "
            + " | ".join(HEADER)
            + " | Min. dist | Overshoot (oracle) | Steps filtered (oracle) |",
            "|---|---|---|" + "---|" * (len(HEADER) + 3),
        ]
        for eps, ours in sorted(metrics["calibration"].items(), key=lambda item: float(item[0])):
            recall = f"{ours['set_recall']:.4f} ({ours['coverage_target']:.3f})"
            if "safe_rate" not in ours:  # no AnySafe filter in this run: the set alone
                lines.append(f"| delta_{eps} (ours) | {ours['delta']:.4f} | {recall} |")
                continue
            lines.append(
                f"| delta_{eps} (ours) | {ours['delta']:.4f} | {recall} | "
                f"{_rates(ours, COLUMNS)} | {ours['mean_min_distance']:.3f} | "
                f"{ours['overshoot']:.3f} ({ours['oracle_overshoot']:.3f}) | "
                f"{ours['intervention_rate']:.3f} ({ours['oracle_intervention_rate']:.3f}) |"
            )
            paper = PAPER_CALIBRATION.get(float(eps))
            if paper is not None:
                overshoot = paper[-1] - float(eps)
                lines.append(
                    f"| delta_{eps} (paper: {PAPER_SETUP}) | | | {_cells(paper)} | "
                    f"{overshoot:.3f} | |"
                )
        lines.append("")
    return lines


def report_lines(metrics: dict) -> list[str]:
    """The report: the test set's tables beside the paper's numbers, then the validation set's.

    Each set has Tables I-III and its references; the settings were chosen on validation.
    """
    lines = [
        "# Dubins car: AnySafe report",
        "",
        f"Preset run folder `{metrics['run_dir']}`; every number below is in `metrics.json`, "
        "measured by the `evaluate` stage of `python -m recipes.dubins`.",
        "",
        f"Evaluation: {metrics['protocol']}",
        "",
        "Settings are chosen on the validation set; the test set's tables come first and no "
        "choice looked at them.",
        "",
    ]
    for split, heading in (("test", "Test set"), ("validation", "Validation set")):
        shared = {key: metrics[key] for key in ("table_i", "table_ii", "eps")}
        lines += _set_sections({**metrics[split], **shared}, heading)
    lines += [
        "## Figures",
        "",
        *[f"![{name}]({name})" for name in metrics["figures"]],
        "",
        "Rollout recording: `rollouts.rrd` (open with `rerun rollouts.rrd`).",
    ]
    return lines
