"""What a robot pays per control step for the latent safety filter: one image in, one action out.

Run from the repository root: ``python -m benchmarks.filter_latency [--threads 1]``. For the
Dubins car (64 and 128 px) and the Franka sweep (64, 128 and 224 px) it builds the ``quick``
preset's world model at that image size and the safety networks the recipes train (random
weights: the cost does not depend on them), and times one control step at batch 1:

- the tracker: the posterior update from the new image and the previous action, the
  `RSSMWorldModel.observe` call that `LatentTracker` makes on every env step;
- the filter: `LeastRestrictiveFilter` around a task policy that returns a constant action; it
  runs the critic on the task action and the fallback actor on every step, whichever action
  it executes.

Each is timed eager, under ``torch.compile`` and as the `torch.export` program that
`export_safety_filter` writes, loaded back from its file (the tracker and the filter in one
program; a camera image above 128 px is resized before it). The table gives the median and the
99th percentile of the whole step in milliseconds and the tracker's share of the median (``-``
for the exported step, whose parts are not timed apart). By
default torch runs on one thread, as one core of a robot's computer would give it. With
``--fallback-candidates K`` every setting is timed twice, with the actor as the fallback and
with a `CriticRefinedActor` over ``K`` candidate actions (``K + 1`` critic evaluations in one
batch; the candidates' values do not change the cost). With ``--imagined-horizon H`` every
eager and compiled setting is also timed with the imagined check (`ImaginedFallbackValue` over
``H`` prior steps, the projector's cosine margin) in the critic's place; it reads the RSSM
state, so it is not exported.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from itertools import product
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from anysafe_trl.modules import (
    CriticRefinedActor,
    FailureProjector,
    ImaginedFallbackValue,
    LeastRestrictiveFilter,
    export_safety_filter,
    load_exported_filter,
    make_constraint_actor,
    make_constraint_critic,
    similarity_margin,
)
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
from recipes.dubins import PRESETS as DUBINS_PRESETS
from recipes.franka_sweep import PRESETS as FRANKA_PRESETS

# The RSSM encodes 32, 64 or 128 px images: a larger camera image is resized to this first.
LARGEST_ENCODED = 128
# (world-model sizes from the quick preset, proprioception size, action size, camera sizes)
TASKS = {
    "dubins": (DUBINS_PRESETS["quick"][1].world_model.model, 2, 1, (64, 128)),
    "franka_sweep": (FRANKA_PRESETS["quick"][1].world_model.model, 3, 3, (64, 128, 224)),
}


def resize_to_encoded(pixels: torch.Tensor) -> torch.Tensor:
    """``[N, 3, H, W]`` camera images resized to 128 px (antialiased bilinear)."""
    size = (LARGEST_ENCODED, LARGEST_ENCODED)
    smaller = F.interpolate(pixels.float(), size, mode="bilinear", antialias=True)
    return smaller.round().clamp(0, 255).to(torch.uint8)


def control_step(model: RSSMWorldModel, shield: LeastRestrictiveFilter) -> Callable:
    """One tracked-and-filtered step: ``(state, window) -> (state, action, tracker seconds)``.

    Camera images above 128 px are first resized to 128 px, which the tracker's time includes.
    """

    def step(previous: TensorDict, window: TensorDict) -> tuple[TensorDict, torch.Tensor, float]:
        start = time.perf_counter()
        pixels = window["pixels"]
        if pixels.shape[-1] > LARGEST_ENCODED:
            window["pixels"] = resize_to_encoded(pixels.flatten(0, 1)).unflatten(
                0, pixels.shape[:2]
            )
        latents = model.observe(window, previous, sample=False).squeeze(-1)
        tracked = time.perf_counter()
        td = TensorDict(
            latent=latents["latent"],
            rssm_state=latents["state"],
            rssm_belief=latents["belief"],
            batch_size=[1],
        )
        action = shield(td)["action"]
        state = TensorDict(state=latents["state"], belief=latents["belief"], batch_size=[1])
        return state, action, tracked - start

    return step


def exported_step(model: RSSMWorldModel, shield: LeastRestrictiveFilter) -> Callable:
    """The same step as the program `export_safety_filter` writes, loaded back from its file.

    The tracker and the filter are one program, so the tracker's time is not measured apart.
    """
    with tempfile.TemporaryDirectory() as folder:
        written = export_safety_filter(LatentTracker(model), shield, Path(folder) / "step.pt2")
        program = load_exported_filter(written)
    later = torch.zeros(1, 1, dtype=torch.bool)
    task_action = torch.zeros(1, model.config.action_dim)
    constraint = shield.constraint[None]

    def step(previous: TensorDict, window: TensorDict) -> tuple[TensorDict, torch.Tensor, float]:
        pixels = window["pixels"][:, 0]
        if pixels.shape[-1] > LARGEST_ENCODED:
            pixels = resize_to_encoded(pixels)
        proprio = window["proprio"][:, 0] if "proprio" in window.keys() else None
        out = program(
            pixels,
            proprio,
            window["prev_action"][:, 0],
            previous["state"],
            previous["belief"],
            later,
            task_action,
            constraint,
        )
        state = TensorDict(state=out["state"], belief=out["belief"], batch_size=[1])
        return state, out["action"], float("nan")

    return step


@torch.no_grad()
def time_steps(
    step: Callable,
    model: RSSMWorldModel,
    image_size: int,
    proprio_dim: int,
    steps: int,
    warmup: int,
) -> tuple[list[float], list[float]]:
    """Wall time of ``steps`` calls of ``step`` and the tracker's part of each, in seconds."""
    generator = torch.Generator().manual_seed(0)
    images = torch.randint(
        0, 256, (16, 1, 1, 3, image_size, image_size), dtype=torch.uint8, generator=generator
    )
    state = model.initial_state(torch.Size([1]))
    action = torch.zeros(1, model.config.action_dim)
    totals, tracker = [], []
    for index in range(warmup + steps):
        window = TensorDict(
            pixels=images[index % len(images)],
            prev_action=action[:, None],
            batch_size=[1, 1],
        )
        if proprio_dim:
            window["proprio"] = torch.zeros(1, 1, proprio_dim)
        start = time.perf_counter()
        state, action, tracked = step(state, window)
        if index >= warmup:
            totals.append(time.perf_counter() - start)
            tracker.append(tracked)
    return totals, tracker


def build(
    config: RSSMConfig,
    proprio_dim: int,
    action_dim: int,
    image_size: int,
    candidates: int = 0,
    imagined_horizon: int = 0,
):
    """The world model and the filter, sized as the recipes train them.

    With ``candidates``, the fallback is a `CriticRefinedActor` over that many actions; with
    ``imagined_horizon``, the task action is checked by `ImaginedFallbackValue` instead of the
    critic.
    """
    encoded = min(image_size, LARGEST_ENCODED)
    model = RSSMWorldModel(
        dataclasses.replace(
            config, image_size=encoded, proprio_dim=proprio_dim, action_dim=action_dim
        )
    ).eval()
    latent_dim = model.config.latent_dim
    sizes = ReachAvoidTrainingConfig()
    networks = {"hidden": sizes.hidden, "constraint_embed": sizes.constraint_embed}
    actor = make_constraint_actor(latent_dim, latent_dim, action_dim, **networks).eval()
    critic = make_constraint_critic(latent_dim, latent_dim, action_dim, **networks).eval()
    task = TensorDictModule(
        lambda latent: torch.zeros(*latent.shape[:-1], action_dim), ["latent"], ["action"]
    )
    fallback = actor
    if candidates:
        turns = torch.linspace(-1.0, 1.0, candidates)[:, None].expand(-1, action_dim)
        fallback = CriticRefinedActor(actor, critic, turns)
    check = critic
    if imagined_horizon:
        margin = similarity_margin(FailureProjector(latent_dim).eval(), constraint_key="constraint")
        check = ImaginedFallbackValue(model, actor, margin, horizon=imagined_horizon)
    shield = LeastRestrictiveFilter(
        task, fallback, check, threshold=0.0, constraint=torch.zeros(latent_dim)
    )
    return model, shield


def compiled(model: RSSMWorldModel, shield: LeastRestrictiveFilter):
    """The same parts with the world model's observe step and the networks compiled."""
    model.observe = torch.compile(model.observe)
    actor = shield.actor.actor if isinstance(shield.actor, CriticRefinedActor) else shield.actor
    actor.module = torch.compile(actor.module)
    if not isinstance(shield.critic, ImaginedFallbackValue):  # its actor and model are compiled
        shield.critic.module = torch.compile(shield.critic.module)  # the refined actor's too
    return model, shield


def percentile(values: list[float], share: float) -> float:
    """The ``share`` quantile of ``values`` (nearest rank)."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(share * len(ordered)))]


def main() -> None:
    """Print median and p99 latency per task, image size and mode."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=30)
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument(
        "--fallback-candidates",
        type=int,
        default=0,
        help="also time a CriticRefinedActor fallback over this many candidate actions",
    )
    parser.add_argument(
        "--imagined-horizon",
        type=int,
        default=0,
        help="also time the imagined check over this many steps in the critic's place",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch 1")
    print(
        "| task | image | mode | check | fallback | median ms | p99 ms | tracker share of median |"
    )
    print("|---|---|---|---|---|---|---|---|")
    modes = ("eager", "export") if args.no_compile else ("eager", "compile", "export")
    fallbacks = (0, args.fallback_candidates) if args.fallback_candidates else (0,)
    checks = (0, args.imagined_horizon) if args.imagined_horizon else (0,)
    for task, (config, proprio_dim, action_dim, image_sizes) in TASKS.items():
        for image_size in image_sizes:
            for mode, candidates, horizon in product(modes, fallbacks, checks):
                if mode == "export" and horizon:
                    continue  # the exported step takes the critic's check only
                model, shield = build(
                    config, proprio_dim, action_dim, image_size, candidates, horizon
                )
                if mode == "compile":
                    model, shield = compiled(model, shield)
                make_step = exported_step if mode == "export" else control_step
                totals, tracker = time_steps(
                    make_step(model, shield),
                    model,
                    image_size,
                    proprio_dim,
                    args.steps,
                    args.warmup,
                )
                median = statistics.median(totals)
                fallback = f"refined, {candidates} candidates" if candidates else "actor"
                check = f"imagined, H = {horizon}" if horizon else "critic"
                share = statistics.median(tracker) / median
                print(
                    f"| {task} | {image_size} px | {mode} | {check} | {fallback} | "
                    f"{1e3 * median:.2f} | {1e3 * percentile(totals, 0.99):.2f} | "
                    f"{'-' if math.isnan(share) else f'{share:.2f}'} |"
                )


if __name__ == "__main__":
    main()
