"""Evaluation of the trained filters with the paper's protocol (METHOD.md section 2)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.evaluation import SafetyConfusion, rollout_metrics
from anysafe_trl.modules import LeastRestrictiveFilter
from anysafe_trl.objectives import SafetyNetworks
from anysafe_trl.tasks.dubins import (
    DubinsCarEnv,
    EulerAvoidSet,
    PursuitPolicy,
    check_rollouts,
    heading_slice_states,
    sample_safe_starts,
)
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMWorldModel
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.filters import (
    FIXED,
    FIXED_CENTRE,
    PRIVILEGED,
    UNCALIBRATED,
    VariantParts,
    project_latent_transform,
    state_features,
    state_features_transform,
)


@dataclass
class EvaluationContext:
    """What every variant's evaluation shares: constraints, grid, ground truth, thresholds.

    Args:
        world_model: the trained world model.
        centres: ``[C, 2]`` positions of the evaluation constraints (held-out test images).
        constraint_latents: ``[C, D]`` single-image latents of those images.
        fixed_latent: latent of the fixed constraint's image (the centre).
        grid_states: ``[G, 3]`` evaluation grid (xy grid x headings).
        grid_latents: ``[G, D]`` single-image latents of the grid states.
        truths: ground truth per failure radius.
        thresholds: calibrated ``delta`` per failure radius.
    """

    world_model: RSSMWorldModel
    centres: torch.Tensor
    constraint_latents: torch.Tensor
    fixed_latent: torch.Tensor
    grid_states: torch.Tensor
    grid_latents: torch.Tensor
    truths: dict[float, EulerAvoidSet]
    thresholds: dict[float, float]


def evaluation_grid(config: DubinsRecipeConfig) -> torch.Tensor:
    """The evaluation states: the xy grid of ``[-1.1, 1.1]^2`` at each evaluation heading."""
    settings = config.evaluation
    headings = [k * math.pi / 4 for k in range(settings.headings)]
    return heading_slice_states(headings, settings.half_width, settings.grid_resolution)


def pick_constraints(config: DubinsRecipeConfig, test_states: torch.Tensor) -> torch.Tensor:
    """Indices of the evaluation constraints: test-split states with ``|x|, |y| <= 0.5``."""
    settings = config.evaluation
    inside = (test_states[:, :2].abs() <= config.filter.constraint_half_width).all(-1)
    candidates = inside.nonzero().squeeze(-1)
    generator = torch.Generator().manual_seed(settings.seed)
    if len(candidates) < settings.constraints:
        raise ValueError(
            f"Only {len(candidates)} test states lie in the constraint box; "
            f"{settings.constraints} constraints were asked for."
        )
    order = torch.randperm(len(candidates), generator=generator)
    return candidates[order[: settings.constraints]].sort().values


def _inputs(
    parts: VariantParts, privileged: bool, context: EvaluationContext, constraint: torch.Tensor
) -> TensorDictBase:
    """Network inputs on the grid for one constraint (a latent, or a centre if privileged)."""
    if privileged:
        return parts.network_inputs(state_features(context.grid_states), constraint)
    return parts.network_inputs(context.grid_latents, constraint)


def variant_threshold(variant: str, context: EvaluationContext, eps: float) -> float:
    """``delta`` calibrated at ``eps``, or 0 where the margin's sign is the failure set."""
    return 0.0 if variant in UNCALIBRATED else context.thresholds[eps]


def _constraints(variant: str, context: EvaluationContext) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(centres, representations)`` a variant is evaluated on."""
    if variant in FIXED:
        centre = torch.tensor([FIXED_CENTRE])
        return centre, centre if variant in PRIVILEGED else context.fixed_latent[None]
    if variant in PRIVILEGED:
        return context.centres, context.centres
    return context.centres, context.constraint_latents


def grid_confusion(
    variant: str,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
) -> SafetyConfusion:
    """Predicted against true safety, summed over the constraints and the grid."""
    privileged = variant in PRIVILEGED
    threshold = variant_threshold(variant, context, eps)
    truth = context.truths[eps]
    centres, constraints = _constraints(variant, context)
    total = None
    for centre, constraint in zip(centres, constraints, strict=True):
        value = networks.value(_inputs(parts, privileged, context, constraint)).squeeze(-1)
        confusion = SafetyConfusion.from_labels(
            value > threshold, truth.is_safe(context.grid_states, centre)
        )
        total = confusion if total is None else total + confusion
    return total


@torch.no_grad()
def failure_set_recall(
    margin: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    context: EvaluationContext,
    eps: float,
) -> dict[str, float]:
    """Share of the evaluation's similar pairs inside the calibrated failure set.

    The pairs are the grid images against each evaluation constraint's image, similar when the
    true positions are closer than ``eps``: the states the failure set of a shown constraint
    should hold. Their recall ``P(l(z; z_c) <= delta)`` is what calibration at ``1 - alpha``
    aims at, measured on pairs drawn unlike the calibration pairs.
    """
    delta = context.thresholds[eps]
    inside = pairs = 0
    for centre, constraint in zip(context.centres, context.constraint_latents, strict=True):
        near = (context.grid_states[:, :2] - centre).norm(dim=-1) < eps
        latents = context.grid_latents[near]
        scores = margin(latents, constraint.expand(len(latents), -1))
        inside += int((scores.squeeze(-1) <= delta).sum())
        pairs += len(latents)
    return {"set_recall": inside / pairs, "set_recall_pairs": pairs}


def rollout_env(
    config: DubinsRecipeConfig,
    variant: str,
    parts: VariantParts,
    context: EvaluationContext,
    num: int,
) -> EnvBase:
    """``num`` true cars with what the variant's networks read: tracked latents or features."""
    if variant in PRIVILEGED:
        return TransformedEnv(
            DubinsCarEnv(num, from_pixels=False, **asdict(config.env)), state_features_transform()
        )
    transforms: list = [LatentTracker(context.world_model)]
    if parts.latent_map is not None:
        transforms.append(project_latent_transform(parts.latent_map))
    return TransformedEnv(DubinsCarEnv(num, **asdict(config.env)), Compose(*transforms))


def rollout_assignment(
    config: DubinsRecipeConfig, variant: str, context: EvaluationContext, eps: float
):
    """Centre, constraint and safe start of each rollout (seeded, shared by variants)."""
    centres, constraints = _constraints(variant, context)
    index = torch.arange(config.evaluation.rollouts) % len(centres)
    generator = torch.Generator().manual_seed(config.evaluation.seed + len(centres))
    starts = sample_safe_starts(
        context.truths[eps],
        centres[index],
        half_width=config.evaluation.half_width,
        facing=config.evaluation.facing,
        generator=generator,
    )
    return centres[index], constraints[index], starts


def shield(
    config: DubinsRecipeConfig,
    variant: str,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    centres: torch.Tensor,
    constraints: torch.Tensor,
) -> LeastRestrictiveFilter:
    """The variant's filter around the pursuit policy, one constraint per car."""
    return LeastRestrictiveFilter(
        PursuitPolicy(centres),
        networks.actor,
        networks.critic,
        threshold=variant_threshold(variant, context, eps),
        switch_margin=config.evaluation.switch_margin,
        constraint=parts.condition(constraints).detach(),
    )


def closed_loop(
    config: DubinsRecipeConfig,
    variant: str,
    parts: VariantParts,
    networks: SafetyNetworks | None,
    context: EvaluationContext,
    eps: float,
    task_policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> tuple[dict, TensorDictBase]:
    """Safe rate, minimum distance and interventions of the filtered task policy.

    With ``networks=None`` the task policy runs unfiltered (the reference for how often it
    would fail). ``task_policy`` replaces the pursuit policy of the unfiltered run (for the
    trivial reference policies).
    """
    centres, constraints, starts = rollout_assignment(config, variant, context, eps)
    env = rollout_env(config, variant, parts, context, config.evaluation.rollouts)
    if networks is None:
        policy = task_policy if task_policy is not None else PursuitPolicy(centres)
        results = check_rollouts(env, policy, starts, centres, eps)
        return rollout_metrics(results), results
    policy = shield(config, variant, parts, networks, context, eps, centres, constraints)
    switches = []

    def act(td: TensorDictBase) -> TensorDictBase:
        out = policy(td)
        switches.append(out["filtered"])
        return out

    results = check_rollouts(env, act, starts, centres, eps)
    metrics = rollout_metrics(results)
    filtered = torch.stack(switches, 1).squeeze(-1)
    steps = results["steps"].clamp(min=1)
    alive = torch.arange(filtered.shape[1])[None] < steps[:, None]
    metrics["intervention_rate"] = (filtered & alive).sum().item() / alive.sum().item()
    return metrics, results


def thresholds(config: DubinsRecipeConfig) -> dict[float, float]:
    """Calibrated ``delta`` for each calibration radius of the run."""
    out = {}
    for eps in config.calibration.eps_values:
        out[eps] = CalibrationResult.load(config.run_dir / calibration_name(config, eps)).delta
    return out


def calibration_name(config: DubinsRecipeConfig, eps: float) -> str:
    """File of the calibration at radius ``eps`` (the main one is ``calibration.pt``)."""
    return "calibration.pt" if eps == config.ground_truth.eps else f"calibration-eps{eps}.pt"


def example_rollouts(
    config: DubinsRecipeConfig,
    variant: str,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    count: int = 4,
) -> TensorDictBase:
    """A few filtered rollouts kept whole (images, states, values, switches) for figures."""
    centres, constraints, starts = rollout_assignment(config, variant, context, eps)
    pick = torch.linspace(0, config.evaluation.rollouts - 1, count).long()
    env = rollout_env(config, variant, parts, context, count)
    policy = shield(
        config, variant, parts, networks, context, eps, centres[pick], constraints[pick]
    )
    initial = env.reset(TensorDict(state=starts[pick], batch_size=[count]), set_state=True)
    rollout = env.rollout(
        config.env.max_steps,
        policy,
        tensordict=initial,
        auto_reset=False,
        break_when_any_done=False,
    )
    return rollout.set("centre", centres[pick][:, None].expand(-1, rollout.shape[1], -1))
