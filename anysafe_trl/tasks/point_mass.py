"""A point mass on the plane seen from above: the smallest image task, one dot per image."""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch

from anysafe_trl.data.episodes import episode_rows
from anysafe_trl.data.offline import OfflineDataset, write_offline_dataset

__all__ = ["collect_point_mass_dataset", "render_point_mass"]


def render_point_mass(positions: torch.Tensor, size: int) -> torch.Tensor:
    """Images ``[N, 3, size, size]`` (uint8) of a Gaussian dot at each position of ``[-1, 1]^2``.

    Args:
        positions: ``[N, 2]`` positions; ``(-1, -1)`` is the top-left corner's pixel edge.
        size: side of the images.

    Examples:
        >>> render_point_mass(torch.zeros(1, 2), 32).shape
        torch.Size([1, 3, 32, 32])
    """
    centres = (torch.arange(size) + 0.5) / size * 2 - 1
    dx = centres[None, None, :] - positions[:, 0, None, None]
    dy = centres[None, :, None] - positions[:, 1, None, None]
    dot = torch.exp(-(dx**2 + dy**2) / (2 * (3 / size) ** 2))
    return (255 * dot).to(torch.uint8)[:, None].expand(-1, 3, -1, -1).contiguous()


def collect_point_mass_dataset(
    path: str | os.PathLike,
    episodes: Mapping[str, int],
    *,
    steps: int = 30,
    image_size: int = 32,
    seed: int = 0,
) -> OfflineDataset:
    """Random velocity commands ``x' = clip(x + 0.1 a, -1, 1)``, ``a ~ U[-1, 1]^2``, to disk.

    Args:
        path: destination folder (must not exist).
        episodes: episodes per split, e.g. ``{"train": 100, "test": 10}``.
        steps: steps per episode (each episode has ``steps + 1`` rows).
        image_size: side of the rendered images.
        seed: seed of the starts and the commands.

    Returns:
        The dataset, with ``"pixels"``, ``"state"`` (the position), ``"prev_action"``,
        ``"is_init"``, ``"terminated"``, ``"truncated"``, ``"episode"`` and ``"step"``.

    Examples:
        >>> import tempfile
        >>> data = collect_point_mass_dataset(tempfile.mkdtemp() + "/pm", {"train": 2}, steps=3)
        >>> data["train"].shape, data["train"]["pixels"].shape[1:]
        (torch.Size([8]), torch.Size([3, 32, 32]))
    """
    generator = torch.Generator().manual_seed(seed)
    splits, first = {}, 0
    for name, count in episodes.items():
        actions = 2 * torch.rand(count, steps, 2, generator=generator) - 1
        states = [1.8 * torch.rand(count, 2, generator=generator) - 0.9]
        for t in range(steps):
            states.append((states[-1] + 0.1 * actions[:, t]).clamp(-1.0, 1.0))
        rows = episode_rows(torch.stack(states, 1), actions, first_episode=first)
        splits[name] = rows.set("pixels", render_point_mass(rows["state"], image_size))
        first += count
    metadata = {"episodes_per_split": dict(episodes), "steps": steps, "image_size": image_size}
    return write_offline_dataset(path, splits, {**metadata, "seed": seed})
