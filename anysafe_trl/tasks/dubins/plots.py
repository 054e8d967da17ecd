"""Figures of safety values on heading slices of the Dubins state space."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence

import torch
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from anysafe_trl.tasks.dubins.ground_truth import AvoidSet

__all__ = ["plot_heading_slices", "heading_slice_states"]


def heading_slice_states(
    headings: Sequence[float], half_width: float = 1.1, resolution: int = 111
) -> torch.Tensor:
    """States on an ``xy`` grid of ``[-half_width, half_width]^2`` at each heading.

    Args:
        headings: the headings of the slices, in radians.
        half_width: half side of the square.
        resolution: grid nodes per axis.

    Returns:
        States of shape ``[len(headings), resolution (y), resolution (x), 3]``.

    Examples:
        >>> heading_slice_states([0.0, 1.0], resolution=5).shape
        torch.Size([2, 5, 5, 3])
    """
    if resolution < 2:
        raise ValueError(f"heading_slice_states: resolution must be >= 2, got {resolution}.")
    axis = torch.linspace(-half_width, half_width, resolution)
    y, x = torch.meshgrid(axis, axis, indexing="ij")
    slices = [torch.stack((x, y, torch.full_like(x, float(heading))), -1) for heading in headings]
    return torch.stack(slices)


def plot_heading_slices(
    truth: AvoidSet,
    centre: Sequence[float] | torch.Tensor,
    *,
    headings: Sequence[float] = (0.0, math.pi / 4, math.pi / 2),
    learned_value: Callable[[torch.Tensor], torch.Tensor] | None = None,
    learned_level: float = 0.0,
    half_width: float = 1.1,
    resolution: int = 111,
    path: str | os.PathLike | None = None,
) -> Figure:
    """Ground-truth unsafe set at several headings, with a learned value's boundary on top.

    One panel per heading (the paper's Fig. 2 layout): the ground-truth unsafe set filled, its
    boundary and the failure disk drawn, and, when ``learned_value`` is given, the contour
    ``learned_value = learned_level`` (the learned filter's boundary) overlaid.

    Args:
        truth: the ground-truth avoid set.
        centre: the failure disk's centre ``(x, y)``.
        headings: headings of the panels, in radians.
        learned_value: maps states ``[N, 3]`` to values ``[N]`` (for example a learned ``V``
            conditioned on this constraint).
        learned_level: the level drawn for ``learned_value`` (its threshold ``delta``).
        half_width: half side of the plotted square.
        resolution: grid nodes per axis.
        path: if given, the figure is saved there as PNG.

    Returns:
        The matplotlib figure.
    """
    centre = torch.as_tensor(centre, dtype=torch.float32)
    states = heading_slice_states(headings, half_width, resolution)
    gt_value = truth.value(states, centre.expand(*states.shape[:-1], 2))
    learned = None
    if learned_value is not None:
        learned = learned_value(states.reshape(-1, 3)).reshape(states.shape[:-1]).detach().cpu()
    # A bare Figure (no pyplot): it uses no GUI backend and is freed with its last reference.
    figure = Figure(figsize=(3.2 * len(headings), 3.4))
    axes = figure.subplots(1, len(headings), squeeze=False)
    extent = (-half_width, half_width, -half_width, half_width)
    for panel, (ax, heading) in enumerate(zip(axes[0], headings, strict=True)):
        unsafe = (gt_value[panel] <= 0).float().numpy()
        ax.imshow(unsafe, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=2.5)
        ax.contour(
            states[panel, ..., 0],
            states[panel, ..., 1],
            gt_value[panel],
            levels=[0.0],
            colors="black",
        )
        ax.add_patch(
            Circle(tuple(centre.tolist()), truth.eps, fill=False, color="tab:blue", ls="--")
        )
        if learned is not None:
            ax.contour(
                states[panel, ..., 0],
                states[panel, ..., 1],
                learned[panel],
                levels=[learned_level],
                colors="tab:red",
            )
        ax.set_title(f"heading {math.degrees(heading):.0f}°")
        ax.set_aspect("equal")
        ax.set_xlim(-half_width, half_width)
        ax.set_ylim(-half_width, half_width)
    caption = "grey: ground-truth unsafe set; dashed: failure disk"
    if learned is not None:
        caption += "; red: learned boundary"
    figure.suptitle(caption, fontsize=9)
    figure.tight_layout()
    if path is not None:
        figure.savefig(path, dpi=100)
    return figure
