"""Collection of the Dubins car world-model dataset."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

import anysafe_trl
from anysafe_trl.data.offline import OfflineDataset, write_offline_dataset
from anysafe_trl.tasks.dubins.env import DubinsCarEnv, DubinsCarParams
from anysafe_trl.tasks.dubins.rendering import render_dubins

__all__ = ["collect_dubins_dataset", "simulate_dubins_episodes"]


def simulate_dubins_episodes(
    num_episodes: int,
    params: DubinsCarParams,
    *,
    generator: torch.Generator,
    num_envs: int = 1024,
    first_episode: int = 0,
    progress: bool = False,
) -> TensorDict:
    """Roll out episodes of uniformly random turn commands with the batched env, states only.

    Episodes start from the env's reset distribution and end when the car leaves the arena
    (``terminated``) or after ``params.max_steps`` steps (``truncated``).

    Args:
        num_episodes: number of episodes.
        params: the benchmark's parameters.
        generator: source of the env seeds and of the actions, for reproducibility.
        num_envs: cars simulated at once.
        first_episode: id of the first episode.
        progress: show a tqdm bar.

    Returns:
        One row per observation, episodes contiguous: ``"state"``, ``"proprio"``,
        ``"prev_action"`` (the action that led to the observation, zeros on the first row),
        ``"is_init"``, ``"terminated"``, ``"truncated"`` (set on an episode's last row),
        ``"episode"`` and ``"step"``.

    Examples:
        >>> import torch
        >>> generator = torch.Generator().manual_seed(0)
        >>> rows = simulate_dubins_episodes(3, DubinsCarParams(), generator=generator)
        >>> rows["episode"].unique().tolist()
        [0, 1, 2]
        >>> int(rows["is_init"].sum()), int((rows["terminated"] | rows["truncated"]).sum())
        (3, 3)
    """
    if num_episodes < 1:
        raise ValueError(
            f"simulate_dubins_episodes: num_episodes must be >= 1, got {num_episodes}."
        )
    chunks = []
    bar = tqdm(total=num_episodes, desc="simulating episodes", unit="ep", disable=not progress)
    done_episodes = 0
    while done_episodes < num_episodes:
        batch = min(num_envs, num_episodes - done_episodes)
        seed = int(torch.randint(2**62, (), generator=generator))
        env = DubinsCarEnv(num_envs=batch, from_pixels=False, seed=seed, **asdict(params))

        def random_turns(td: TensorDictBase) -> TensorDictBase:
            return td.set("action", 2 * torch.rand(td.shape + (1,), generator=generator) - 1)

        rollout = env.rollout(params.max_steps, random_turns, break_when_any_done=False)
        chunks.append(_episode_rows(rollout, first_episode + done_episodes))
        done_episodes += batch
        bar.update(batch)
    bar.close()
    return torch.cat(chunks)


def _episode_rows(rollout: TensorDictBase, first_episode: int) -> TensorDict:
    """Turn a ``[num_envs, T]`` rollout into the rows of each env's first episode."""
    num_envs, horizon = rollout.shape
    done = rollout["next", "done"].squeeze(-1)
    # A transition belongs to the first episode while no earlier step was done.
    in_episode = (done.cumsum(1) - done.int()) == 0
    first_row = torch.ones(num_envs, 1, dtype=torch.bool)
    keep = torch.cat((first_row, in_episode), 1)

    def with_first(first: torch.Tensor, later: torch.Tensor) -> torch.Tensor:
        return torch.cat((first.unsqueeze(1), later), 1)[keep]

    no_flag = torch.zeros(num_envs, 1, dtype=torch.bool)
    state = with_first(rollout["state"][:, 0], rollout["next", "state"])
    return TensorDict(
        state=state,
        proprio=torch.stack((state[:, 2].cos(), state[:, 2].sin()), -1),
        prev_action=with_first(torch.zeros(num_envs, 1), rollout["action"]),
        is_init=with_first(~no_flag, torch.zeros_like(done).unsqueeze(-1)),
        terminated=with_first(no_flag, rollout["next", "terminated"]),
        truncated=with_first(no_flag, rollout["next", "truncated"]),
        episode=(first_episode + torch.arange(num_envs)).unsqueeze(1).expand(-1, horizon + 1)[keep],
        step=torch.arange(horizon + 1).expand(num_envs, -1)[keep],
        batch_size=[int(keep.sum())],
    )


def collect_dubins_dataset(
    path: str | os.PathLike,
    episodes: Mapping[str, int],
    params: DubinsCarParams | None = None,
    *,
    seed: int = 0,
    num_envs: int = 1024,
    render_batch: int = 4096,
    progress: bool = True,
) -> OfflineDataset:
    """Collect the Dubins world-model dataset of the AnySafe protocol and write it to disk.

    Random turn commands ``u ~ U[-max_turn_rate, max_turn_rate]``, starts
    ``xy ~ U[-start_half_width, start_half_width]^2`` with headings roughly toward the centre,
    up to ``max_steps`` steps; episodes end when the car leaves the arena. Every observation
    is rendered to ``"pixels"``. Splits get disjoint episode ids in the order given.

    Args:
        path: destination folder (must not exist); written atomically.
        episodes: number of episodes per split, e.g. ``{"train": 1000, "val": 100}``.
        params: benchmark parameters; defaults to
            [`DubinsCarParams`][anysafe_trl.tasks.dubins.DubinsCarParams].
        seed: seed of the whole collection.
        num_envs: cars simulated at once (the episodes depend on it: each batch of cars gets
            one seed; it is recorded in the metadata).
        render_batch: images rendered at once.
        progress: show tqdm bars.

    Returns:
        The dataset, opened from disk.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp() + "/dubins"
        >>> data = collect_dubins_dataset(folder, {"train": 4, "test": 2},
        ...                               DubinsCarParams(image_size=16), progress=False)
        >>> data.split_names, data["train"]["pixels"].shape[1:]
        (['train', 'test'], torch.Size([3, 16, 16]))
    """
    params = params if params is not None else DubinsCarParams()
    if not episodes:
        raise ValueError("collect_dubins_dataset: episodes must name at least one split.")
    for name, count in episodes.items():
        if not isinstance(count, int) or count < 1:
            raise ValueError(
                f"collect_dubins_dataset: split {name!r} needs >= 1 episodes, got {count!r}."
            )
    generator = torch.Generator().manual_seed(seed)
    size = params.image_size
    splits, first = {}, 0
    for name, count in episodes.items():
        rows = simulate_dubins_episodes(
            count,
            params,
            generator=generator,
            num_envs=num_envs,
            first_episode=first,
            progress=progress,
        )
        rows["pixels"] = torch.zeros((), dtype=torch.uint8).expand(rows.shape[0], 3, size, size)
        splits[name] = rows
        first += count

    def render_pixels(name: str, stored: TensorDictBase) -> None:
        rows = stored.shape[0]
        bar = tqdm(total=rows, desc=f"rendering {name}", unit="img", disable=not progress)
        for start in range(0, rows, render_batch):
            stop = min(start + render_batch, rows)
            stored["pixels"][start:stop] = render_dubins(
                stored["state"][start:stop], size, params.half_width
            )
            bar.update(stop - start)
        bar.close()

    metadata = {
        "env": "DubinsCar",
        "env_params": asdict(params),
        "seed": seed,
        "num_envs": num_envs,
        "episodes_per_split": dict(episodes),
        "policy": "uniform random turn commands",
        "library_version": anysafe_trl.__version__,
    }
    return write_offline_dataset(
        path, splits, metadata, placeholders=["pixels"], fill=render_pixels
    )
