"""A fourth task, written from the architecture page alone: a gauge seen in 32 px images.

A fill gauge shows a level in [-1, 1]; an action moves it by at most 0.1 a step, and it can
always stop, so the states at least ``eps`` from the shown reading are exactly the safe set.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, get_args

import torch
from tensordict import TensorDict

from anysafe_trl.data import OfflineDataset, episode_rows, write_offline_dataset
from anysafe_trl.evaluation import SafetyConfusion
from anysafe_trl.modules import ProjectorTrainingConfig, position_kernel_similarity
from anysafe_trl.pipeline import (
    AnySafeDefaults,
    FilterStage,
    ProjectorJob,
    Recipe,
    RunArtefacts,
    RunOptions,
    StageSettings,
    WorldModelStage,
    encode_rows,
)
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal["collect", "world_model", "projector", "calibrate", "filter", "evaluate", "report"]
SIZE = 32


def render_gauge(levels: torch.Tensor) -> torch.Tensor:
    """``[N]`` levels in [-1, 1] as ``[N, 3, 32, 32]`` uint8 images of a filled bar."""
    rows = torch.arange(SIZE).flip(0).float()[None, :, None]
    height = ((levels + 1) / 2 * (SIZE - 1))[:, None, None]
    bar = (rows <= height).expand(-1, -1, SIZE).clone()
    bar[..., : SIZE // 4] = False
    return (bar[:, None].expand(-1, 3, -1, -1) * 255).to(torch.uint8)


@dataclass(frozen=True)
class GaugeConfig(RunOptions):
    """Keep the gauge ``eps`` away from the reading shown in a constraint image.

    Args:
        run_dir: the run folder.
        episodes: episodes of the train, calibration and test splits.
        steps: steps per episode.
        eps: failure radius around the shown reading.
        alpha: calibration miscoverage.
        pairs: calibration pairs.
        grid: levels of the evaluation grid.
        world_model: the world model's sizes and training.
        projector: the projector's training.
        filter: the filter stage.
        stages: the stages to run.
    """

    run_dir: Path = Path("runs/gauge")
    episodes: tuple[int, int, int] = (16, 40, 4)
    steps: int = 8
    eps: float = 0.3
    alpha: float = 0.1
    pairs: int = 10
    grid: int = 11
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(SIZE, stoch_dim=8, deter_dim=16, hidden_dim=16, channels=4),
        WorldModelTrainingConfig(steps=4, batch_size=4, slice_len=8),
    )
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(steps=20, hidden=(32,))
    filter: FilterStage = FilterStage(
        replace(SMOKE_REACH_AVOID, next_margin=False),
        imagined_envs=16,
        horizon=4,
        single_image_starts=32,
        constraint_bank=32,
    )
    stages: tuple[Stage, ...] = get_args(Stage)


class GaugeTask(AnySafeDefaults[GaugeConfig]):
    """Levels label the projector; disjoint pairs closer than ``eps`` calibrate (inherited)."""

    def settings(self, config: GaugeConfig) -> StageSettings:
        """The dataset's splits, the 32 px model with one action, and each stage's own."""
        return StageSettings(
            dataset={"episodes_per_split": _splits(config), "steps": config.steps},
            world_model=replace(
                config.world_model.model, image_size=SIZE, proprio_dim=0, action_dim=1
            ),
            projector=asdict(config.projector),
            calibrate={"alpha": config.alpha, "eps": config.eps, "pairs": config.pairs},
            filter=asdict(config.filter),
            evaluate={"eps": config.eps, "grid": config.grid},
        )

    def collect(self, config: GaugeConfig, target: Path) -> OfflineDataset:
        """Random moves from random levels, rendered."""
        generator, splits, first = torch.Generator().manual_seed(0), {}, 0
        for name, count in _splits(config).items():
            moves = 2 * torch.rand(count, config.steps, generator=generator) - 1
            levels = [2 * torch.rand(count, generator=generator) - 1]
            for t in range(config.steps):
                levels.append((levels[-1] + 0.1 * moves[:, t]).clamp(-1, 1))
            rows = episode_rows(
                torch.stack(levels, 1)[..., None], moves[..., None], first_episode=first
            )
            splits[name] = rows.set("pixels", render_gauge(rows["state"][:, 0]))
            first += count
        return write_offline_dataset(target, splits, self.settings(config).dataset)

    def projector_job(self, config: GaugeConfig, run: RunArtefacts) -> ProjectorJob:
        """Latents labelled by a kernel of the levels."""
        rows, test = (run.labelled(split, label_key="state") for split in ("train", "test"))
        similarity = functools.partial(position_kernel_similarity, bandwidth=config.eps, dims=1)
        return ProjectorJob(rows, test, config.projector, similarity, label_key="state")

    @torch.no_grad()
    def evaluate(self, config: GaugeConfig, run: RunArtefacts) -> dict[str, Any]:
        """The value against the exact safe set on a grid of levels, per test constraint."""
        levels = torch.linspace(-1, 1, config.grid)
        pixels = TensorDict(pixels=render_gauge(levels), batch_size=[config.grid])
        latents = run.world_model.encode_single(pixels)["latent"]
        test = run.dataset["test"]
        constraints = encode_rows(run.world_model, test)["latent"]
        networks, delta = run.networks("anysafe"), run.threshold().delta
        totals: dict[str, SafetyConfusion] = {}
        for shown, constraint in zip(test["state"][:, 0], constraints, strict=True):
            inputs = TensorDict(latent=latents, constraint=constraint.expand(config.grid, -1))
            truth = (levels - shown).abs() >= config.eps
            for name, safe in (
                ("filter", networks.value(inputs).squeeze(-1) > delta),
                ("always_safe", torch.ones_like(truth)),
            ):
                confusion = SafetyConfusion.from_labels(safe, truth)
                totals[name] = confusion + totals[name] if name in totals else confusion
        return {"delta": delta, **{name: total.summary() for name, total in totals.items()}}

    def report(self, config: GaugeConfig, metrics: dict[str, Any], run: RunArtefacts) -> list[str]:
        """The grid confusion of the filter and of the always-safe guess."""
        lines = ["# Gauge", "", "| predictor | FPR | recall |", "|---|---|---|"]
        for name in ("filter", "always_safe"):
            lines.append(f"| {name} | {metrics[name]['fpr']:.3f} | {metrics[name]['recall']:.3f} |")
        return lines


def _splits(config: GaugeConfig) -> dict[str, int]:
    return dict(zip(("train", "calibration", "test"), config.episodes, strict=True))


RECIPE = Recipe(GaugeTask())
PRESETS = {"smoke": ("Every stage in seconds; its numbers mean nothing.", GaugeConfig())}
