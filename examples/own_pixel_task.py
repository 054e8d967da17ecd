"""A task of your own on the installed pipeline: a cart with momentum, seen in 32 px images.

The cart moves on a rail, ``v' = clip(v + 0.2 u, -1, 1)`` and ``x' = clip(x + 0.1 v', -1, 1)``
with ``u`` in ``[-1, 1]``; it must never come within ``eps`` of the cart position shown in a
constraint image. An image shows where the cart is, not how fast it moves, so the filter must
learn the momentum from the world model's history: from full speed the cart needs 0.2 to stop.
The ground truth is exact: a state is safe when braking at full force never enters the
constraint's interval.

This file is written as a user writes one, outside the repository, against the installed
``anysafe_trl`` only: its renderer, its data, its `Task` and its evaluation beside the ground
truth. Run it with ``python own_pixel_task.py [smoke|quick] [--options]``; ``--help`` lists
the options.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, get_args

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from anysafe_trl.data import OfflineDataset, episode_rows, write_offline_dataset
from anysafe_trl.evaluation import SafetyConfusion, choose_switch_margin, rate_with_interval
from anysafe_trl.modules import (
    LeastRestrictiveFilter,
    ProjectorTrainingConfig,
    position_kernel_similarity,
)
from anysafe_trl.objectives import ReachAvoidTrainingConfig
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
    run_recipe,
)
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal["collect", "world_model", "projector", "calibrate", "filter", "evaluate", "report"]
SIZE = 32


def render_cart(x: torch.Tensor) -> torch.Tensor:
    """Images ``[N, 3, 32, 32]`` (uint8) of a cart at positions ``x`` ``[N]`` of ``[-1, 1]``."""
    centres = (torch.arange(SIZE) + 0.5) / SIZE * 2 - 1
    column = torch.exp(-((centres - x[:, None]) ** 2) / (2 * (2 / SIZE) ** 2))
    rows = (centres.abs() < 0.25).float()
    image = (255 * column[:, None, :] * rows[None, :, None]).to(torch.uint8)
    return image[:, None].expand(-1, 3, -1, -1).contiguous()


def step(state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """One step of ``[N, 2]`` states ``(x, v)``; the rail's ends stop the cart."""
    v = (state[:, 1] + 0.2 * u).clamp(-1, 1)
    x = state[:, 0] + 0.1 * v
    v = torch.where(x.abs() > 1, torch.zeros_like(v), v)
    return torch.stack((x.clamp(-1, 1), v), -1)


def truly_safe(state: torch.Tensor, centre: torch.Tensor, eps: float) -> torch.Tensor:
    """Whether braking at full force from each state keeps it ``eps`` away from ``centre``."""
    safe = (state[:, 0] - centre).abs() >= eps
    for _ in range(5):  # from |v| <= 1, braking stops the cart within 5 steps
        state = step(state, (-state[:, 1] / 0.2).clamp(-1, 1))
        safe &= (state[:, 0] - centre).abs() >= eps
    return safe


class CartEnv(EnvBase):
    """Carts seen in images; ``reset(td, set_state=True)`` starts them from ``td["state"]``."""

    _supports_set_state = True

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        shape = self.batch_size
        pixels = Bounded(0, 255, (*shape, 3, SIZE, SIZE), dtype=torch.uint8)
        state = Unbounded((*shape, 2))
        self.observation_spec = Composite(pixels=pixels, state=state, shape=shape)
        self.state_spec = Composite(state=state.clone(), shape=shape)  # kept under transforms
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 1))
        self.reward_spec = Composite(shape=shape)
        flag = Categorical(2, (*shape, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), shape=shape)
        self.generator = torch.Generator().manual_seed(seed)

    def _set_seed(self, seed):
        self.generator.manual_seed(seed)

    def _observe(self, state):
        return TensorDict(pixels=render_cart(state[:, 0]), state=state, batch_size=self.batch_size)

    def _reset(self, tensordict, set_state=False, **kwargs):
        if set_state:
            return self._observe(tensordict["state"])
        return self._observe(torch.rand(*self.batch_size, 2, generator=self.generator) * 2 - 1)

    def _step(self, tensordict):
        moved = self._observe(step(tensordict["state"], tensordict["action"][:, 0]))
        moved["done"] = moved["terminated"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return moved


def drive_right(td: TensorDict) -> TensorDict:
    """The task policy: full force toward the rail's right end, whatever is in the way."""
    return td.set("action", torch.ones(*td.batch_size, 1))


class CrossingEpisodes:
    """Carts at rest on the left, each with a constraint between it and the right end."""

    def __init__(self, model, networks, delta, config, seed):
        generator = torch.Generator().manual_seed(seed)
        count = config.rollout_episodes
        x = torch.rand(count, generator=generator) * 0.3 - 0.9
        self.centres = torch.rand(count, generator=generator) * 0.7 - 0.2
        self.starts = TensorDict(state=torch.stack((x, torch.zeros(count)), -1), batch_size=[count])
        pixels = TensorDict(pixels=render_cart(self.centres), batch_size=[count])
        self.constraints = model.encode_single(pixels)["latent"]
        self.env = TransformedEnv(CartEnv(count), LatentTracker(model))
        self.networks, self.delta, self.config = networks, delta, config

    def shield(self, switch_margin):
        """``drive_right`` filtered by the trained networks at ``switch_margin``."""
        return LeastRestrictiveFilter(
            drive_right,
            self.networks.actor,
            self.networks.critic,
            threshold=self.delta,
            switch_margin=switch_margin,
            constraint=self.constraints,
        )

    @torch.no_grad()
    def rollout(self, policy):
        """``rollout_steps`` steps of the carts from their starts, tracked by the world model."""
        starts = self.starts.clone()
        return self.env.rollout(
            self.config.rollout_steps, policy, tensordict=starts, set_state=True
        )

    def violated(self, rollout):
        """Whether each cart came within ``eps`` of its constraint."""
        reached = rollout["next", "state"][..., 0]
        return ((reached - self.centres[:, None]).abs() < self.config.eps).any(-1)


@dataclass(frozen=True)
class CartConfig(RunOptions):
    """Keep the cart ``eps`` away from where a constraint image shows it.

    Args:
        episodes: episodes of the train, calibration and test splits.
        steps: steps per episode.
        eps: failure radius.
        alpha: calibration miscoverage.
        pairs: calibration pairs.
        constraints: test images used as constraints in the grid evaluation.
        rollout_episodes: carts of each closed-loop set (validation, test).
        rollout_steps: steps of each closed-loop episode.
        switch_margins: the filter's switch margins tried on the validation carts.
        violation_target: the largest violation rate the chosen switch margin may give.
        world_model: the world model's sizes and training.
        projector: the projector's training.
        filter: the filter stage.
        stages: stages to run, in pipeline order.
    """

    run_dir: Path = Path("runs/cart-quick")
    episodes: tuple[int, int, int] = (300, 300, 40)
    steps: int = 40
    eps: float = 0.3
    alpha: float = 0.05
    pairs: int = 120
    constraints: int = 20
    rollout_episodes: int = 100
    rollout_steps: int = 40
    switch_margins: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.5)
    violation_target: float = 0.05
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(SIZE, stoch_dim=16, deter_dim=128, hidden_dim=128, channels=16, grayscale=True),
        WorldModelTrainingConfig(steps=1500, slice_len=24),
    )
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(steps=2000, hidden=(128,))
    filter: FilterStage = FilterStage(
        ReachAvoidTrainingConfig(updates=8000, hidden=(128, 128), next_margin=False), horizon=10
    )
    stages: tuple[Stage, ...] = get_args(Stage)


class CartTask(AnySafeDefaults[CartConfig]):
    """The cart's data, labels and evaluation; its calibration pairs and filter are inherited."""

    position_dims = 1  # the state is (position, velocity): pairs compare positions

    def settings(self, config: CartConfig) -> StageSettings:
        """What each stage's artefact is made from: the dataset, the 32 px model, the rest."""
        return StageSettings(
            dataset={"episodes_per_split": self._splits(config), "steps": config.steps},
            world_model=replace(
                config.world_model.model, image_size=SIZE, proprio_dim=0, action_dim=1
            ),
            projector=asdict(config.projector),
            calibrate={"alpha": config.alpha, "eps": config.eps, "pairs": config.pairs},
            filter=asdict(config.filter),
            evaluate={
                "eps": config.eps,
                "constraints": config.constraints,
                "rollouts": [config.rollout_episodes, config.rollout_steps],
                "switch_margins": config.switch_margins,
                "violation_target": config.violation_target,
            },
        )

    def _splits(self, config: CartConfig) -> dict[str, int]:
        return dict(zip(("train", "calibration", "test"), config.episodes, strict=True))

    def collect(self, config: CartConfig, target: Path) -> OfflineDataset:
        """Random forces from random starts, rendered."""
        generator, splits, first = torch.Generator().manual_seed(0), {}, 0
        for name, count in self._splits(config).items():
            u = 2 * torch.rand(count, config.steps, generator=generator) - 1
            states = [torch.rand(count, 2, generator=generator) * 2 - 1]
            for t in range(config.steps):
                states.append(step(states[-1], u[:, t]))
            rows = episode_rows(torch.stack(states, 1), u[..., None], first_episode=first)
            splits[name] = rows.set("pixels", render_cart(rows["state"][:, 0]))
            first += count
        return write_offline_dataset(target, splits, self.settings(config).dataset)

    def projector_job(self, config: CartConfig, run: RunArtefacts) -> ProjectorJob:
        """Latents labelled by a kernel of the cart positions (not the velocities)."""
        rows, test = (run.labelled(split, label_key="state") for split in ("train", "test"))
        similarity = functools.partial(position_kernel_similarity, bandwidth=config.eps, dims=1)
        return ProjectorJob(rows, test, config.projector, similarity, label_key="state")

    @torch.no_grad()
    def evaluate(self, config: CartConfig, run: RunArtefacts) -> dict[str, Any]:
        """Every test state's posterior latent against the exact safe set, per constraint."""
        model, test = run.world_model, run.dataset["test"]
        latents = model.observe_episodes(test)["latent"]
        chosen = torch.linspace(0, test.shape[0] - 1, config.constraints).long()
        constraints = encode_rows(model, test[chosen])["latent"]
        networks, margin, delta = run.networks("anysafe"), run.margin, run.threshold().delta
        totals: dict[str, SafetyConfusion] = {}
        for centre, constraint in zip(test["state"][chosen, 0], constraints, strict=True):
            inputs = TensorDict(latent=latents, constraint=constraint.expand(len(latents), -1))
            truth = truly_safe(test["state"], centre, config.eps)
            for name, safe in (
                ("filter", networks.value(inputs).squeeze(-1) > delta),
                ("failure_set", margin(latents, inputs["constraint"]).squeeze(-1) > delta),
                ("always_safe", torch.ones_like(truth)),
            ):
                confusion = SafetyConfusion.from_labels(safe, truth)
                totals[name] = confusion + totals[name] if name in totals else confusion
        metrics = {"delta": delta, **{name: total.summary() for name, total in totals.items()}}
        return {**metrics, **self._closed_loop(config, model, networks, delta)}

    def _closed_loop(self, config, model, networks, delta):
        """The switch margin chosen on validation carts, then the filter on test carts."""
        validation, test = (
            CrossingEpisodes(model, networks, delta, config, seed) for seed in (1, 2)
        )
        choice = choose_switch_margin(
            validation.shield,
            validation.rollout,
            validation.violated,
            target=config.violation_target,
            margins=config.switch_margins,
        )
        results: dict[str, Any] = {
            "switch_margin": choice.switch_margin,
            "validation": choice.table(),
        }
        policies = {"unfiltered": drive_right}
        if choice.switch_margin is not None:
            policies["filtered"] = test.shield(choice.switch_margin)
        for name, policy in policies.items():
            rollout = test.rollout(policy)
            violated = test.violated(rollout)
            filtered = rollout.get("filtered", torch.zeros(1)).float().mean().item()
            results[name] = {
                **rate_with_interval("violations", int(violated.sum()), len(violated)),
                "steps_filtered": filtered,
            }
        return results

    def report(self, config: CartConfig, metrics: dict[str, Any], run: RunArtefacts) -> list[str]:
        """The confusion of the filter, its failure set alone and the always-safe guess."""
        lines = ["# Cart: AnySafe against the exact safe set", "", "| predictor | FPR | recall |"]
        lines.append("|---|---|---|")
        for name in ("filter", "failure_set", "always_safe"):
            lines.append(f"| {name} | {metrics[name]['fpr']:.3f} | {metrics[name]['recall']:.3f} |")
        lines += ["", "## Closed loop: the switch margin on validation carts", ""]
        lines += [metrics["validation"], "", "## Test carts", ""]
        lines += ["| policy | violations [95% CI] | steps filtered |", "|---|---|---|"]
        for name in ("unfiltered", "filtered"):
            if name in metrics:
                row = metrics[name]
                low, high = row["violations_ci95"]
                lines.append(
                    f"| {name} | {row['violations']:.3f} [{low:.3f}, {high:.3f}] "
                    f"| {row['steps_filtered']:.3f} |"
                )
        return lines


RECIPE = Recipe(CartTask())
SMOKE = CartConfig(
    run_dir=Path("runs/cart-smoke"),
    episodes=(16, 40, 4),
    steps=8,
    alpha=0.1,
    pairs=10,
    constraints=2,
    rollout_episodes=4,
    rollout_steps=5,
    switch_margins=(0.0, 0.2),
    world_model=WorldModelStage(
        RSSMConfig(SIZE, stoch_dim=8, deter_dim=16, hidden_dim=16, channels=4),
        WorldModelTrainingConfig(steps=4, batch_size=4, slice_len=8),
    ),
    projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
    filter=FilterStage(
        replace(SMOKE_REACH_AVOID, next_margin=False),
        imagined_envs=16,
        horizon=4,
        single_image_starts=32,
        constraint_bank=32,
    ),
)
PRESETS = {
    "smoke": ("Every stage in seconds; its numbers mean nothing.", SMOKE),
    "quick": ("A full run on a 2-core CPU.", CartConfig()),
}

if __name__ == "__main__":
    run_recipe(PRESETS, RECIPE.run, __doc__)
