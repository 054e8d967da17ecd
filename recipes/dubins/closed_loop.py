"""Closed-loop rollouts of the Dubins filters: the protocol, the oracle and the hard starts."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose

from anysafe_trl.evaluation import (
    rate_with_interval,
    rescue_rates,
    rollout_metrics,
)
from anysafe_trl.modules import CriticRefinedActor, LeastRestrictiveFilter
from anysafe_trl.objectives import SafetyNetworks
from anysafe_trl.tasks.dubins import (
    DubinsCarEnv,
    GroundTruthFilter,
    PursuitPolicy,
    check_rollouts,
    sample_safe_starts,
)
from anysafe_trl.transforms import LatentTracker
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.context import (
    EvaluationContext,
    variant_constraints,
    variant_threshold,
)
from recipes.dubins.filters import (
    VARIANTS,
    DubinsVariant,
    VariantParts,
    project_latent_transform,
    state_features_transform,
)


def rollout_env(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
    parts: VariantParts,
    context: EvaluationContext,
    num: int,
) -> EnvBase:
    """``num`` true cars with what the variant's networks read: tracked latents or features."""
    if variant.privileged:
        return TransformedEnv(
            DubinsCarEnv(num, from_pixels=False, **asdict(config.env)), state_features_transform()
        )
    transforms: list = [LatentTracker(context.world_model)]
    if parts.latent_map is not None:
        transforms.append(project_latent_transform(parts.latent_map))
    return TransformedEnv(DubinsCarEnv(num, **asdict(config.env)), Compose(*transforms))


def rollout_assignment(
    config: DubinsRecipeConfig, variant: DubinsVariant, context: EvaluationContext, eps: float
):
    """Centre, constraint and safe start of each rollout (seeded by the set, shared by all)."""
    centres, constraints = variant_constraints(variant, context)
    index = torch.arange(config.evaluation.rollouts) % len(centres)
    generator = torch.Generator().manual_seed(context.seed + len(centres))
    starts = sample_safe_starts(
        context.truths[eps],
        centres[index],
        half_width=config.evaluation.half_width,
        facing=config.evaluation.facing,
        generator=generator,
    )
    return centres[index], constraints[index], starts


def refined_fallback(config: DubinsRecipeConfig, networks: SafetyNetworks):
    """The fallback the filters run: the actor, refined by the critic over the candidates."""
    if not config.evaluation.fallback_candidates:
        return networks.actor
    turns = torch.linspace(-1.0, 1.0, config.evaluation.fallback_candidates)
    return CriticRefinedActor(networks.actor, networks.critic, turns[:, None])


def fallback_label(config: DubinsRecipeConfig) -> str:
    """The fallback in a table row's words: ``refined (9 candidates)`` or ``actor (paper)``."""
    count = config.evaluation.fallback_candidates
    return f"refined ({count} candidates)" if count else "actor (paper)"


def shield(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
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
        refined_fallback(config, networks),
        networks.critic,
        threshold=variant_threshold(variant, context, eps),
        switch_margin=config.evaluation.switch_margin,
        constraint=parts.condition(constraints).detach(),
    )


def filtered_rollouts(
    env: EnvBase, policy, starts: torch.Tensor, centres: torch.Tensor, eps: float
) -> tuple[dict, TensorDictBase]:
    """Roll a filter out, checked against the disks, with the share of steps it filtered."""
    switches = []

    def act(td: TensorDictBase) -> TensorDictBase:
        out = policy(td)
        switches.append(out["filtered"])
        return out

    results = check_rollouts(env, act, starts, centres, eps)
    filtered = torch.stack(switches, 1).squeeze(-1)
    steps = results["steps"].clamp(min=1)
    alive = torch.arange(filtered.shape[1])[None] < steps[:, None]
    metrics: dict[str, Any] = rollout_metrics(results)
    metrics.update(
        rate_with_interval("intervention_rate", int((filtered & alive).sum()), int(alive.sum()))
    )
    return metrics, results


def closed_loop(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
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
    if networks is None:  # the task policies read the true state: no images, no tracking
        env = DubinsCarEnv(config.evaluation.rollouts, from_pixels=False, **asdict(config.env))
        policy = task_policy if task_policy is not None else PursuitPolicy(centres)
        results = check_rollouts(env, policy, starts, centres, eps)
        return rollout_metrics(results), results
    env = rollout_env(config, variant, parts, context, config.evaluation.rollouts)
    policy = shield(config, variant, parts, networks, context, eps, centres, constraints)
    return filtered_rollouts(env, policy, starts, centres, eps)


def oracle_loop(
    config: DubinsRecipeConfig, context: EvaluationContext, eps: float
) -> tuple[dict, TensorDictBase]:
    """The ground-truth least-restrictive filter around the pursuit policy, on AnySafe's starts.

    It is the floor for the minimum distance and for the steps filtered.
    """
    centres, _, starts = rollout_assignment(config, VARIANTS["anysafe"], context, eps)
    env = DubinsCarEnv(config.evaluation.rollouts, from_pixels=False, **asdict(config.env))
    oracle = GroundTruthFilter(
        PursuitPolicy(centres),
        context.truths[eps],
        centres,
        config.env,
        candidates=config.evaluation.oracle_candidates,
    )
    return filtered_rollouts(env, oracle, starts, centres, eps)


def whole_rollouts(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    pick: torch.Tensor,
) -> TensorDictBase:
    """The evaluation's filtered rollouts ``pick`` kept whole: images, states, values, switches."""
    centres, constraints, starts = rollout_assignment(config, variant, context, eps)
    env = rollout_env(config, variant, parts, context, len(pick))
    policy = shield(
        config, variant, parts, networks, context, eps, centres[pick], constraints[pick]
    )
    initial = env.reset(TensorDict(state=starts[pick], batch_size=[len(pick)]), set_state=True)
    rollout = env.rollout(
        config.env.max_steps,
        policy,
        tensordict=initial,
        auto_reset=False,
        break_when_any_done=False,
    )
    return rollout.set("centre", centres[pick][:, None].expand(-1, rollout.shape[1], -1))


def example_rollouts(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    count: int = 4,
) -> TensorDictBase:
    """A few filtered rollouts kept whole, spread over the evaluation's starts, for figures."""
    pick = torch.linspace(0, config.evaluation.rollouts - 1, count).long()
    return whole_rollouts(config, variant, parts, networks, context, eps, pick)


def with_rescue(metrics: dict, results: TensorDictBase, alone: TensorDictBase) -> dict:
    """``metrics`` with the rescue rates of ``results`` against the task policy ``alone``."""
    return {**metrics, **rescue_rates(results, alone)}


def hard_config(config: DubinsRecipeConfig) -> DubinsRecipeConfig:
    """The configuration whose rollouts start from the hard starts (all head at the disk)."""
    return dataclasses.replace(
        config,
        evaluation=dataclasses.replace(config.evaluation, facing=config.evaluation.hard_facing),
    )


def hard_starts(config, parts, networks, context, eps) -> dict:
    """AnySafe, the oracle and the pursuit alone from the hard starts (all head at the disk)."""
    hard = hard_config(config)
    anysafe = VARIANTS["anysafe"]
    alone = closed_loop(hard, anysafe, parts, None, context, eps)
    return {
        "facing": config.evaluation.hard_facing,
        "anysafe": with_rescue(
            *closed_loop(hard, anysafe, parts, networks, context, eps), alone[1]
        ),
        "oracle": with_rescue(*oracle_loop(hard, context, eps), alone[1]),
        "no_filter": alone[0],
    }


def fallback_description(config: DubinsRecipeConfig) -> str:
    """What the filters' fallback is, in words, for the report."""
    count = config.evaluation.fallback_candidates
    if not count:
        return "the fallback is the trained actor"
    return (
        f"the fallback is the trained actor, or whichever of {count} evenly spaced turn rates "
        "in [-1, 1] the critic values higher"
    )


def actor_fallback(config, parts, networks, context, eps, unfiltered) -> dict:
    """AnySafe with the actor alone as its fallback (the paper's filter), on both start sets."""
    actor_only = dataclasses.replace(
        config, evaluation=dataclasses.replace(config.evaluation, fallback_candidates=0)
    )
    anysafe = VARIANTS["anysafe"]
    metrics = with_rescue(
        *closed_loop(actor_only, anysafe, parts, networks, context, eps), unfiltered
    )
    metrics["fallback"] = fallback_label(actor_only)
    if config.evaluation.hard_facing is not None:  # the oracle's hard starts are measured once
        hard = hard_config(actor_only)
        _, alone = closed_loop(hard, anysafe, parts, None, context, eps)
        metrics["hard_starts"] = with_rescue(
            *closed_loop(hard, anysafe, parts, networks, context, eps), alone
        )
    return metrics
