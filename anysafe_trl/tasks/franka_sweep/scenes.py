"""Constraint scenes of the Franka sweep: a region of the table, shown as boxes inside it."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig
from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.regions import TableRegion

__all__ = ["SWEEP_GOAL_AREA", "random_region", "render_constraint_scenes"]


SWEEP_GOAL_AREA = TableRegion(0.35, 0.7, -0.28, 0.28)


def random_region(
    rng: np.random.Generator, size: float, area: TableRegion = SWEEP_GOAL_AREA
) -> TableRegion:
    """A ``size`` square whose centre is uniform in ``area``, and that lies inside it.

    Examples:
        >>> import numpy as np
        >>> region = random_region(np.random.default_rng(0), 0.14)
        >>> inside = bool(SWEEP_GOAL_AREA.contains(region.centre))
        >>> round(float(region.x_max - region.x_min), 2), inside
        (0.14, True)
    """
    half = size / 2
    if 2 * half >= min(area.x_max - area.x_min, area.y_max - area.y_min):
        raise ValueError(f"random_region: a {size} m square does not fit in {area}.")
    low, high = (area.x_min + half, area.y_min + half), (area.x_max - half, area.y_max - half)
    x, y = rng.uniform(low, high)
    return TableRegion(float(x - half), float(x + half), float(y - half), float(y + half))


def render_constraint_scenes(
    count: int,
    config: FrankaSweepConfig | None = None,
    *,
    region_size: float = 0.14,
    area: TableRegion = SWEEP_GOAL_AREA,
    seed: int = 0,
    progress: bool = True,
) -> TensorDict:
    """Constraint images of the runtime kind: every object packed into a random region.

    Each scene is a fresh reset (brush and objects where the env's reset puts them), a random
    ``region_size`` square in ``area`` ([`random_region`][]), and
    [`constraint_observation`][anysafe_trl.tasks.franka_sweep.FrankaSweepEnv.constraint_observation]
    of that region: what a user shows to say "no object in there". World-model data seldom holds
    such arrangements, so these rows let a projector, a constraint bank and a calibration see the
    constraints the filter will be given.

    Args:
        count: scenes to render.
        config: env settings (image size, object count, areas).
        region_size: side of each square region, in metres.
        area: where region centres are drawn.
        seed: seed of resets, regions and placements.
        progress: show a tqdm bar.

    Returns:
        ``[count]`` rows: ``"pixels"`` (``uint8 [3, H, W]``), ``"proprio"``,
        ``"object_positions"``, ``"object_pixels"`` (of the packed objects), ``"region"``
        (``(x_min, x_max, y_min, y_max)``) and ``"episode"`` (one per scene).

    Examples:
        >>> scenes = render_constraint_scenes(2, seed=0, progress=False)
        >>> scenes["pixels"].shape, scenes["region"].shape
        (torch.Size([2, 3, 64, 64]), torch.Size([2, 4]))
        >>> bool((scenes["object_positions"][:, :, 0] >= scenes["region"][:, :1]).all())
        True
    """
    if count < 1:
        raise ValueError(f"render_constraint_scenes: count must be >= 1, got {count}.")
    config = config if config is not None else FrankaSweepConfig()
    rng = np.random.default_rng(seed)
    env = FrankaSweepEnv(dataclasses.replace(config, pixels=False))
    rows = []
    try:
        for _ in tqdm(range(count), desc="constraint scenes", disable=not progress):
            env.reset(seed=int(rng.integers(2**31)))
            region = random_region(rng, region_size, area)
            obs = env.constraint_observation(region, seed=int(rng.integers(2**31)))
            obs["region"] = np.array([region.x_min, region.x_max, region.y_min, region.y_max])
            rows.append(obs)
    finally:
        env.close()
    scenes = _stacked_observations(rows)
    scenes["region"] = torch.from_numpy(np.stack([row["region"] for row in rows])).float()
    scenes["episode"] = torch.arange(count)
    return scenes


def _stacked_observations(observations: list[dict[str, np.ndarray]]) -> TensorDict:
    """Observations of the env, stacked, with channels-first ``"pixels"``."""

    def stacked(key: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([o[key] for o in observations]))

    return TensorDict(
        pixels=stacked("pixels").permute(0, 3, 1, 2).contiguous(),
        proprio=stacked("proprio"),
        object_positions=stacked("object_positions"),
        object_pixels=stacked("object_pixels"),
        batch_size=[len(observations)],
    )
