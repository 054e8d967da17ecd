"""The point-mass report: the grid confusion table."""

from __future__ import annotations

from typing import Any


def report_lines(metrics: dict[str, Any]) -> list[str]:
    """The grid confusion of the filter, its failure set and the always-safe guess."""
    lines = ["# Point mass: AnySafe on a grid", "", "| predictor | FPR | recall | B.Acc. |"]
    lines.append("|---|---|---|---|")
    for name in ("filter", "failure_set", "always_safe"):
        row = metrics[name]
        lines.append(
            f"| {name} | {row['fpr']:.3f} | {row['recall']:.3f} | {row['balanced_accuracy']:.3f} |"
        )
    return lines
