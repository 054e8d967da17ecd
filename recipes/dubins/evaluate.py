"""Evaluation of the trained filters with the paper's protocol (METHOD.md section 2)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose
from tqdm.auto import tqdm

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import DatasetError, OfflineDataset
from anysafe_trl.evaluation import (
    SafetyConfusion,
    rate_with_interval,
    rescue_rates,
    rollout_metrics,
)
from anysafe_trl.modules import CriticRefinedActor, LeastRestrictiveFilter
from anysafe_trl.objectives import SafetyNetworks, load_safety_networks
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.pipeline.stages import filter_path
from anysafe_trl.tasks.dubins import (
    ConstantTurnPolicy,
    DubinsCarEnv,
    EulerAvoidSet,
    GroundTruthFilter,
    PursuitPolicy,
    check_rollouts,
    heading_slice_states,
    plot_heading_slices,
    sample_safe_starts,
)
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMWorldModel, load_world_model
from recipes.dubins.config import TABLE_I, TABLE_II, DubinsRecipeConfig
from recipes.dubins.filters import (
    FIXED_CENTRE,
    VARIANTS,
    DubinsVariant,
    VariantParts,
    build_variant,
    encode_states,
    filter_parts,
    fixed_classifier,
    project_latent_transform,
    state_features,
    state_features_transform,
)
from recipes.dubins.report import calibrated_sets_figure, record_rollouts, trajectories_figure

# The evaluation's two sets of episodes, and the dataset split each draws its constraints from.
EVALUATION_SPLITS = {"validation": "val", "test": "test"}


@dataclass
class EvaluationContext:
    """What every variant's evaluation on one set of episodes shares.

    The constraints, the grid, the ground truths and the thresholds.

    Args:
        world_model: the trained world model.
        centres: ``[C, 2]`` positions of the evaluation constraints (held-out images).
        constraint_latents: ``[C, D]`` single-image latents of those images.
        fixed_latent: latent of the fixed constraint's image (the centre).
        grid_states: ``[G, 3]`` evaluation grid (xy grid x headings).
        grid_latents: ``[G, D]`` single-image latents of the grid states.
        truths: ground truth per failure radius.
        thresholds: calibrated ``delta`` per failure radius.
        split: the set of episodes, ``"validation"`` or ``"test"``.
        seed: seed of the set's constraint choice and starts.
    """

    world_model: RSSMWorldModel
    centres: torch.Tensor
    constraint_latents: torch.Tensor
    fixed_latent: torch.Tensor
    grid_states: torch.Tensor
    grid_latents: torch.Tensor
    truths: dict[float, EulerAvoidSet]
    thresholds: dict[float, float]
    split: str = "test"
    seed: int = 1


def truth_radii(config: DubinsRecipeConfig) -> list[float]:
    """Failure radii with a ground truth: the main one and each calibration radius."""
    return sorted({config.ground_truth.eps, *config.calibration.eps_values})


def load_truth(config: DubinsRecipeConfig, eps: float) -> EulerAvoidSet:
    """The ground truth of radius ``eps`` for the env's own Euler dynamics."""
    env = config.env
    return EulerAvoidSet(eps, speed=env.speed, dt=env.dt, max_turn_rate=env.max_turn_rate)


def evaluation_grid(config: DubinsRecipeConfig) -> torch.Tensor:
    """The evaluation states: the xy grid of ``[-1.1, 1.1]^2`` at each evaluation heading."""
    settings = config.evaluation
    headings = [k * math.pi / 4 for k in range(settings.headings)]
    return heading_slice_states(headings, settings.half_width, settings.grid_resolution)


def pick_constraints(config: DubinsRecipeConfig, states: torch.Tensor, seed: int) -> torch.Tensor:
    """Indices of the evaluation constraints: held-out states with ``|x|, |y| <= 0.5``."""
    settings = config.evaluation
    inside = (states[:, :2].abs() <= config.filter.constraint_half_width).all(-1)
    candidates = inside.nonzero().squeeze(-1)
    generator = torch.Generator().manual_seed(seed)
    if len(candidates) < settings.constraints:
        raise DatasetError(
            f"Only {len(candidates)} held-out states lie in the constraint box; "
            f"{settings.constraints} constraints were asked for (--evaluation.constraints)."
        )
    order = torch.randperm(len(candidates), generator=generator)
    return candidates[order[: settings.constraints]].sort().values


def grid_inputs(
    parts: VariantParts, privileged: bool, context: EvaluationContext, constraint: torch.Tensor
) -> TensorDictBase:
    """Network inputs on the grid for one constraint (a latent, or a centre if privileged)."""
    if privileged:
        return parts.network_inputs(state_features(context.grid_states), constraint)
    return parts.network_inputs(context.grid_latents, constraint)


def variant_threshold(variant: DubinsVariant, context: EvaluationContext, eps: float) -> float:
    """``delta`` calibrated at ``eps``, or 0 where the margin's sign is the failure set."""
    return context.thresholds[eps] if variant.calibrated else 0.0


def variant_constraints(
    variant: DubinsVariant, context: EvaluationContext
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(centres, representations)`` a variant is evaluated on."""
    if variant.fixed:
        centre = torch.tensor([FIXED_CENTRE])
        return centre, centre if variant.privileged else context.fixed_latent[None]
    if variant.privileged:
        return context.centres, context.centres
    return context.centres, context.constraint_latents


def grid_confusion(
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    fallback: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> SafetyConfusion:
    """Predicted against true safety, summed over the constraints and the grid.

    The prediction is ``Q(z, a) > delta`` at the action ``a`` the fallback takes: the actor's
    by default (``V(z) = Q(z, pi(z))``, the paper's grid), or that of a deployed fallback
    such as a [`CriticRefinedActor`][anysafe_trl.modules.CriticRefinedActor].
    """
    privileged = variant.privileged
    threshold = variant_threshold(variant, context, eps)
    truth = context.truths[eps]
    centres, constraints = variant_constraints(variant, context)
    choose = fallback if fallback is not None else networks.actor
    total = None
    for centre, constraint in zip(centres, constraints, strict=True):
        inputs = grid_inputs(parts, privileged, context, constraint)
        with torch.no_grad():
            value = networks.critic(choose(inputs.clone(False)))["state_action_value"]
        confusion = SafetyConfusion.from_labels(
            value.squeeze(-1) > threshold, truth.is_safe(context.grid_states, centre)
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
    metrics = rollout_metrics(results)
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


def thresholds(config: DubinsRecipeConfig) -> dict[float, float]:
    """Calibrated ``delta`` for each calibration radius of the run."""
    out = {}
    for eps in config.calibration.eps_values:
        out[eps] = CalibrationResult.load(config.run_dir / calibration_name(config, eps)).delta
    return out


def calibration_name(config: DubinsRecipeConfig, eps: float) -> str:
    """File of the calibration at radius ``eps`` (the main one is ``calibration.pt``)."""
    return "calibration.pt" if eps == config.ground_truth.eps else f"calibration-eps{eps}.pt"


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


def evaluation_contexts(
    config: DubinsRecipeConfig,
    model: RSSMWorldModel,
    dataset: OfflineDataset,
    fixed_latent: torch.Tensor,
) -> dict[str, EvaluationContext]:
    """The validation and the test set of the evaluation.

    Their constraints are held-out images of the dataset's ``val`` and ``test`` splits, each
    chosen with its own seed; the encoded grid, ground truths and thresholds are shared.
    """
    grid = evaluation_grid(config).reshape(-1, 3)
    grid_latents = encode_states(model, grid, config)
    truths = {eps: load_truth(config, eps) for eps in truth_radii(config)}
    seeds = {"validation": config.evaluation.validation_seed, "test": config.evaluation.test_seed}
    contexts = {}
    for split, dataset_split in EVALUATION_SPLITS.items():
        rows = dataset[dataset_split]
        chosen = pick_constraints(config, rows["state"][:], seeds[split])
        contexts[split] = EvaluationContext(
            world_model=model,
            centres=rows["state"][chosen][:, :2],
            constraint_latents=encode_rows(model, rows[chosen])["latent"],
            fixed_latent=fixed_latent,
            grid_states=grid,
            grid_latents=grid_latents,
            truths=truths,
            thresholds=thresholds(config),
            split=split,
            seed=seeds[split],
        )
    return contexts


def load_run_context(
    config: DubinsRecipeConfig, variant: str = "anysafe", split: str = "validation"
) -> tuple[dict, EvaluationContext]:
    """The shared filter parts and one evaluation set's context of a run folder.

    For diagnostics, which look at the validation set unless told otherwise. The parts
    include what ``variant`` needs beyond them (Latent-Fix's failure classifier).
    """
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    shared = filter_parts(config, model, dataset)
    context = evaluation_contexts(config, model, dataset, shared["fixed_latent"])[split]
    if variant == "latent_fix":
        shared["classifier"] = fixed_classifier(config, model, dataset)
    return shared, context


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


def evaluate_set(
    config: DubinsRecipeConfig,
    loaded: dict[str, tuple[VariantParts, SafetyNetworks]],
    unfiltered_parts: VariantParts,
    context: EvaluationContext,
) -> dict:
    """Every loaded filter on one set of episodes (validation or test), with the references.

    Args:
        config: the recipe configuration.
        loaded: each variant's parts and networks, by name.
        unfiltered_parts: the AnySafe variant's parts (its constraints give the unfiltered
            references their starts).
        context: the set's constraints, grid, ground truths and thresholds.

    Returns:
        Per variant, the grid confusion (``V = Q(z, pi(z))``, and ``deployed_grid`` with the
        value of the deployed fallback's action where it is refined) and the closed-loop
        rollouts with rescue rates; the unfiltered pursuit, the ground-truth oracle, the hard
        starts and each calibration radius (for AnySafe, each beside the oracle); the
        calibrated sets' recall on the set's pairs; the trivial reference policies; AnySafe
        with the actor alone as its fallback, where the fallback is refined.
    """
    eps = config.ground_truth.eps
    anysafe = VARIANTS["anysafe"]
    metrics: dict = {"variants": {}, "calibration": {}}
    metrics["no_filter"], alone = closed_loop(config, anysafe, unfiltered_parts, None, context, eps)
    oracles = {radius: oracle_loop(config, context, radius) for radius in truth_radii(config)}
    metrics["oracle"] = with_rescue(*oracles[eps], alone)
    refined = bool(config.evaluation.fallback_candidates)
    for name, (parts, networks) in loaded.items():
        variant = VARIANTS[name]
        confusion = grid_confusion(variant, parts, networks, context, eps)
        rollouts, results = closed_loop(config, variant, parts, networks, context, eps)
        own_alone = alone
        if name != "anysafe":  # a variant with its own constraints has its own reference
            own_alone = closed_loop(config, variant, parts, None, context, eps)[1]
        measured = {
            "fallback": fallback_label(config),
            **confusion.summary(),
            **with_rescue(rollouts, results, own_alone),
        }
        if refined:
            fallback = refined_fallback(config, networks)
            deployed = grid_confusion(variant, parts, networks, context, eps, fallback=fallback)
            measured["deployed_grid"] = deployed.summary()
        metrics["variants"][name] = measured
        print(f"[evaluate] {context.split} {name}: {measured}")
    if "anysafe" in loaded:
        parts, networks = loaded["anysafe"]
        if config.evaluation.hard_facing is not None:
            metrics["hard_starts"] = hard_starts(config, parts, networks, context, eps)
        for radius in config.calibration.eps_values:
            if radius == eps:  # the main threshold: measured above
                measured = metrics["variants"]["anysafe"]
            else:
                confusion = grid_confusion(anysafe, parts, networks, context, radius)
                rollouts, _ = closed_loop(config, anysafe, parts, networks, context, radius)
                measured = {**confusion.summary(), **rollouts}
            metrics["calibration"][str(radius)] = {
                "delta": context.thresholds[radius],
                **{k: v for k, v in measured.items() if k != "deployed_grid"},
                "overshoot": measured["mean_min_distance"] - radius,
                "oracle_overshoot": oracles[radius][0]["mean_min_distance"] - radius,
                "oracle_intervention_rate": oracles[radius][0]["intervention_rate"],
            }
        if refined:
            metrics["actor_fallback"] = actor_fallback(config, parts, networks, context, eps, alone)
    for radius in config.calibration.eps_values:  # the calibrated set on the set's pairs
        metrics["calibration"].setdefault(str(radius), {"delta": context.thresholds[radius]})
        metrics["calibration"][str(radius)].update(
            failure_set_recall(unfiltered_parts.margin, context, radius),
            coverage_target=1 - config.calibration.alpha,
        )
    metrics["references"] = {
        name: with_rescue(
            *closed_loop(config, anysafe, unfiltered_parts, None, context, eps, policy), alone
        )
        for name, policy in (
            ("straight", ConstantTurnPolicy(0.0)),
            ("hard_left", ConstantTurnPolicy(1.0)),
        )
    }
    return metrics


def evaluate_filters(config: DubinsRecipeConfig, dataset: OfflineDataset) -> dict:
    """Every trained filter on the validation and the test episodes, with the references.

    Args:
        config: the recipe configuration.
        dataset: the run's dataset (its ``val`` and ``test`` splits give the constraints).

    Returns:
        ``validation`` and ``test``: the metrics of [`evaluate_set`][] on each set of
        episodes; the figures written to the run folder (from the test set) and the protocol.
    """
    torch.manual_seed(config.evaluation.test_seed)
    model = load_world_model(config.run_dir / "world_model.pt")
    shared = filter_parts(config, model, dataset)
    contexts = evaluation_contexts(config, model, dataset, shared["fixed_latent"])
    if "latent_fix" in config.filter.selected():
        shared["classifier"] = fixed_classifier(config, model, dataset)
    loaded = {}
    for name in config.filter.selected():
        variant = VARIANTS[name]
        loaded[name] = (
            build_variant(config, variant, shared),
            load_safety_networks(filter_path(config, variant)),
        )
    anysafe_parts = (
        loaded["anysafe"][0]
        if "anysafe" in loaded
        else build_variant(config, VARIANTS["anysafe"], shared)
    )
    metrics: dict = {
        split: evaluate_set(config, loaded, anysafe_parts, context)
        for split, context in tqdm(contexts.items(), desc="evaluate", disable=not config.progress)
    }
    metrics["figures"] = (
        figures(config, *loaded["anysafe"], contexts["test"]) if "anysafe" in loaded else []
    )
    settings = config.evaluation
    metrics.update(
        run_dir=str(config.run_dir),
        eps=config.ground_truth.eps,
        table_i=list(TABLE_I),
        table_ii=list(TABLE_II),
        protocol=(
            f"two disjoint sets of episodes, validation (constraints from the dataset's val "
            f"split, seed {settings.validation_seed}) and test (its test split, seed "
            f"{settings.test_seed}); in each, {settings.constraints} constraints from held-out "
            f"images, {settings.grid_resolution}x{settings.grid_resolution} xy grid of "
            f"[-{settings.half_width}, {settings.half_width}]^2 at {settings.headings} headings "
            f"(k pi/4), images rendered and encoded; {settings.rollouts} closed-loop rollouts "
            "from ground-truth-safe starts under a pursuit task policy, latents tracked from "
            f"the real images every step, switch margin {settings.switch_margin}; "
            f"{fallback_description(config)}; the oracle is the least-restrictive filter with "
            f"the exact value on the car's state ({settings.oracle_candidates} turn rates)."
        ),
    )
    return metrics


def figures(config, parts, networks, context) -> list[str]:
    """Value slices for two constraints, calibrated sets, example trajectories, a recording."""
    eps = config.ground_truth.eps
    names = []

    def value_of(constraint):
        def value(states: torch.Tensor) -> torch.Tensor:
            latents = encode_states(context.world_model, states, config)
            return networks.value(parts.network_inputs(latents, constraint)).squeeze(-1)

        return value

    for i in range(min(2, len(context.centres))):
        name = f"value_slices_constraint{i}.png"
        plot_heading_slices(
            context.truths[eps],
            context.centres[i],
            learned_value=value_of(context.constraint_latents[i]),
            learned_level=context.thresholds[eps],
            resolution=61,
            path=config.run_dir / name,
        )
        names.append(name)
    truths = {radius: context.truths[radius] for radius in config.calibration.eps_values}
    calibrated_sets_figure(
        truths,
        context.centres[0],
        value_of(context.constraint_latents[0]),
        context.thresholds,
        config.run_dir / "calibrated_sets.png",
    )
    rollout = example_rollouts(config, VARIANTS["anysafe"], parts, networks, context, eps)
    trajectories_figure(rollout, eps, config.run_dir / "trajectories.png")
    record_rollouts(rollout, config.run_dir / "rollouts.rrd")
    return [*names, "calibrated_sets.png", "trajectories.png"]
