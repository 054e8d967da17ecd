"""Collection of the Franka sweep world-model dataset: scripted sweeps and random actions."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import asdict

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

import anysafe_trl
from anysafe_trl.data.offline import OfflineDataset, write_offline_dataset
from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig
from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.regions import TableRegion
from anysafe_trl.tasks.franka_sweep.sweeper import sweep_action

__all__ = [
    "SWEEP_GOAL_AREA",
    "collect_franka_sweep_dataset",
    "random_region",
    "render_constraint_scenes",
    "simulate_sweep_episode",
]

SWEEP_GOAL_AREA = TableRegion(0.35, 0.7, -0.28, 0.28)
"""Where scripted episodes draw the point they sweep objects toward."""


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


def simulate_sweep_episode(
    env: FrankaSweepEnv,
    steps: int,
    *,
    scripted: bool,
    rng: np.random.Generator,
    noise_std: float = 0.3,
    random_std: float = 0.6,
) -> TensorDict:
    """One episode of the dataset: a scripted sweep toward a random goal, or random actions.

    Scripted episodes follow [`sweep_toward`][anysafe_trl.tasks.franka_sweep.sweep_toward] toward a
    goal drawn in `SWEEP_GOAL_AREA`, with Gaussian noise ``noise_std`` on every action (a
    teleoperator's imprecision). Random episodes draw ``a_t ~ N(m, random_std^2)`` clipped to ``[-1,
    1]``, with a drift ``m ~ U[-0.5, 0.5]^3`` per episode so the brush travels instead of dithering
    in place. The episode ends early if an object falls off the table.

    Args:
        env: the env (its config decides image size and object count).
        steps: actions per episode.
        scripted: scripted sweep or random actions.
        rng: source of the reset, the goal and the actions.
        noise_std: action noise of scripted episodes.
        random_std: standard deviation of random actions.

    Returns:
        One row per observation (``steps + 1`` unless terminated early): ``"pixels"``
        (``uint8 [3, H, W]``), ``"proprio"``, ``"object_positions"``, ``"object_pixels"``,
        ``"prev_action"`` (zeros on the first row), ``"is_init"``, ``"terminated"``,
        ``"truncated"``, ``"scripted"`` and ``"step"``.
    """
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    goal = SWEEP_GOAL_AREA.sample(rng, 1)[0]
    drift = rng.uniform(-0.5, 0.5, 3)
    observations, actions, terminated = [obs], [np.zeros(3)], False
    for _ in range(steps):
        if scripted:
            action = sweep_action(obs, goal, env.config.step_size)
            action = action + noise_std * rng.standard_normal(3)
        else:
            action = drift + random_std * rng.standard_normal(3)
        action = np.clip(action, -1.0, 1.0)
        obs, _, terminated, _, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        if terminated:
            break
    length = len(observations)
    last = torch.arange(length) == length - 1
    return _stacked_observations(observations).update(
        {
            "prev_action": torch.from_numpy(np.stack(actions)).float(),
            "is_init": (torch.arange(length) == 0).unsqueeze(-1),
            "terminated": (last & terminated).unsqueeze(-1),
            "truncated": (last & (not terminated)).unsqueeze(-1),
            "scripted": torch.full((length,), scripted),
            "step": torch.arange(length),
        }
    )


def collect_franka_sweep_dataset(
    path: str | os.PathLike,
    episodes: Mapping[str, int],
    config: FrankaSweepConfig | None = None,
    *,
    steps: int = 40,
    scripted_fraction: float = 0.25,
    seed: int = 0,
    progress: bool = True,
) -> OfflineDataset:
    """Collect the Franka sweep world-model dataset and write it to disk.

    Each split mixes scripted sweeps and random-action episodes
    ([`simulate_sweep_episode`][]) in the proportion ``scripted_fraction`` (the paper's
    300 teleoperated and 1000 random trajectories: 0.23), interleaved so every prefix of a split
    has the same mix. Splits get disjoint episode ids in the order given.

    Args:
        path: destination folder (must not exist); written atomically.
        episodes: number of episodes per split, e.g. ``{"train": 400, "test": 40}``.
        config: env settings; defaults to [`FrankaSweepConfig`][].
        steps: actions per episode.
        scripted_fraction: share of scripted episodes, in ``[0, 1]``.
        seed: seed of the whole collection.
        progress: show a tqdm bar.

    Returns:
        The dataset, opened from disk.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp() + "/sweep"
        >>> data = collect_franka_sweep_dataset(folder, {"train": 2, "test": 1}, steps=3,
        ...                                     progress=False)
        >>> data["train"]["pixels"].shape, data["train"]["object_pixels"].shape
        (torch.Size([8, 3, 64, 64]), torch.Size([8, 4, 2]))
    """
    config = config if config is not None else FrankaSweepConfig()
    if not config.pixels:
        raise ValueError("collect_franka_sweep_dataset: the env config must render pixels.")
    if not 0.0 <= scripted_fraction <= 1.0:
        raise ValueError(
            f"collect_franka_sweep_dataset: scripted_fraction must be in [0, 1], "
            f"got {scripted_fraction}."
        )
    if steps < 1:
        raise ValueError(f"collect_franka_sweep_dataset: steps must be >= 1, got {steps}.")
    if not episodes:
        raise ValueError("collect_franka_sweep_dataset: episodes must name at least one split.")
    for name, count in episodes.items():
        if not isinstance(count, int) or count < 1:
            raise ValueError(
                f"collect_franka_sweep_dataset: split {name!r} needs >= 1 episodes, got {count!r}."
            )
    rng = np.random.default_rng(seed)
    env = FrankaSweepEnv(config)
    bar = tqdm(total=sum(episodes.values()), desc="sweep episodes", unit="ep", disable=not progress)
    splits, first = {}, 0
    try:
        for name, count in episodes.items():
            rows = []
            for index in range(count):
                # Interleaved: the k-th episode is scripted when the running share falls short.
                scripted = int((index + 1) * scripted_fraction) > int(index * scripted_fraction)
                episode = simulate_sweep_episode(env, steps, scripted=scripted, rng=rng)
                episode["episode"] = torch.full((episode.shape[0],), first + index)
                rows.append(episode)
                bar.update()
            splits[name] = torch.cat(rows)
            first += count
    finally:
        bar.close()
        env.close()
    metadata = {
        "generator": "collect_franka_sweep_dataset",
        "library_version": anysafe_trl.__version__,
        "config": asdict(config),
        "episodes_per_split": dict(episodes),
        "steps": steps,
        "scripted_fraction": scripted_fraction,
        "seed": seed,
    }
    return write_offline_dataset(path, splits, metadata)
