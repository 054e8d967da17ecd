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
from anysafe_trl.data import OfflineDataset
from anysafe_trl.evaluation import SafetyConfusion, rescue_rate, rollout_metrics
from anysafe_trl.modules import CriticRefinedActor, LeastRestrictiveFilter
from anysafe_trl.objectives import SafetyNetworks, load_safety_networks
from anysafe_trl.tasks.dubins import (
    ConstantTurnPolicy,
    DubinsCarEnv,
    EulerAvoidSet,
    PursuitPolicy,
    check_rollouts,
    heading_slice_states,
    plot_heading_slices,
    sample_safe_starts,
)
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMWorldModel, load_world_model
from recipes.common.runs import encode_rows
from recipes.common.stages import filter_path
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.filters import (
    FIXED_CENTRE,
    TABLE_I,
    TABLE_II,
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
) -> SafetyConfusion:
    """Predicted against true safety, summed over the constraints and the grid."""
    privileged = variant.privileged
    threshold = variant_threshold(variant, context, eps)
    truth = context.truths[eps]
    centres, constraints = variant_constraints(variant, context)
    total = None
    for centre, constraint in zip(centres, constraints, strict=True):
        value = networks.value(grid_inputs(parts, privileged, context, constraint)).squeeze(-1)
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
    """Centre, constraint and safe start of each rollout (seeded, shared by variants)."""
    centres, constraints = variant_constraints(variant, context)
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
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
    centres: torch.Tensor,
    constraints: torch.Tensor,
) -> LeastRestrictiveFilter:
    """The variant's filter around the pursuit policy, one constraint per car."""
    fallback = networks.actor
    if config.evaluation.fallback_candidates:
        turns = torch.linspace(-1.0, 1.0, config.evaluation.fallback_candidates)
        fallback = CriticRefinedActor(networks.actor, networks.critic, turns[:, None])
    return LeastRestrictiveFilter(
        PursuitPolicy(centres),
        fallback,
        networks.critic,
        threshold=variant_threshold(variant, context, eps),
        switch_margin=config.evaluation.switch_margin,
        constraint=parts.condition(constraints).detach(),
    )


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


def evaluation_context(
    config: DubinsRecipeConfig,
    model: RSSMWorldModel,
    dataset: OfflineDataset,
    fixed_latent: torch.Tensor,
) -> EvaluationContext:
    """Constraints from held-out test images, the encoded grid, ground truths and thresholds."""
    test = dataset["test"]
    chosen = pick_constraints(config, test["state"][:])
    grid = evaluation_grid(config).reshape(-1, 3)
    return EvaluationContext(
        world_model=model,
        centres=test["state"][chosen][:, :2],
        constraint_latents=encode_rows(model, test[chosen])["latent"],
        fixed_latent=fixed_latent,
        grid_states=grid,
        grid_latents=encode_states(model, grid, config),
        truths={eps: load_truth(config, eps) for eps in truth_radii(config)},
        thresholds=thresholds(config),
    )


def load_run_context(
    config: DubinsRecipeConfig, variant: str = "anysafe"
) -> tuple[dict, EvaluationContext]:
    """The shared filter parts and the evaluation context of a run folder (for diagnostics).

    The parts include what ``variant`` needs beyond them (Latent-Fix's failure classifier).
    """
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    shared = filter_parts(config, model, dataset)
    context = evaluation_context(config, model, dataset, shared["fixed_latent"])
    if variant == "latent_fix":
        shared["classifier"] = fixed_classifier(config, model, dataset)
    return shared, context


def hard_starts(config, parts, networks, context, eps) -> dict:
    """AnySafe and the unfiltered pursuit from the hard starts (all heading at the disk)."""
    hard = dataclasses.replace(
        config,
        evaluation=dataclasses.replace(config.evaluation, facing=config.evaluation.hard_facing),
    )
    anysafe = VARIANTS["anysafe"]
    filtered = closed_loop(hard, anysafe, parts, networks, context, eps)
    alone = closed_loop(hard, anysafe, parts, None, context, eps)
    return {
        "facing": config.evaluation.hard_facing,
        "anysafe": {**filtered[0], "rescue_rate": rescue_rate(filtered[1], alone[1])},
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
    metrics, results = closed_loop(actor_only, anysafe, parts, networks, context, eps)
    metrics["rescue_rate"] = rescue_rate(results, unfiltered)
    if config.evaluation.hard_facing is not None:
        metrics["hard_starts"] = hard_starts(actor_only, parts, networks, context, eps)["anysafe"]
    return metrics


def evaluate_filters(config: DubinsRecipeConfig, dataset: OfflineDataset) -> dict:
    """Every trained filter on the grid and in closed loop, with the protocol's references.

    Args:
        config: the recipe configuration.
        dataset: the run's dataset (its test split gives the constraints).

    Returns:
        The metrics: per variant, the grid confusion and the closed-loop rollouts; the
        unfiltered pursuit, the hard starts and each calibration radius (for AnySafe); the
        calibrated sets' recall on evaluation pairs; the trivial reference policies; AnySafe
        with the actor alone as its fallback, where the fallback is refined by the critic; the
        figures written to the run folder.
    """
    torch.manual_seed(config.evaluation.seed)
    model = load_world_model(config.run_dir / "world_model.pt")
    variants = [VARIANTS[name] for name in config.filter.selected()]
    # The grid is encoded before Latent-Fix's classifier is loaded (or trained, if missing),
    # as it always was, so that the numbers below do not move.
    shared = filter_parts(config, model, dataset)
    context = evaluation_context(config, model, dataset, shared["fixed_latent"])
    if "latent_fix" in config.filter.selected():
        shared["classifier"] = fixed_classifier(config, model, dataset)
    eps = config.ground_truth.eps
    metrics: dict = {"variants": {}, "calibration": {}, "figures": []}
    loaded, results = {}, {}
    for variant in tqdm(variants, desc="evaluate", disable=not config.progress):
        loaded[variant.name] = parts, networks = (
            build_variant(config, variant, shared),
            load_safety_networks(filter_path(config, variant)),
        )
        confusion = grid_confusion(variant, parts, networks, context, eps)
        rollouts, results[variant.name] = closed_loop(
            config, variant, parts, networks, context, eps
        )
        metrics["variants"][variant.name] = {**confusion.summary(), **rollouts}
        print(f"[evaluate] {variant.name}: {metrics['variants'][variant.name]}")
    anysafe = VARIANTS["anysafe"]
    if "anysafe" in loaded:
        parts, networks = loaded["anysafe"]
    else:  # the unfiltered reference only needs the env the AnySafe variant runs on
        parts, networks = build_variant(config, anysafe, shared), None
    metrics["no_filter"], alone = closed_loop(config, anysafe, parts, None, context, eps)
    if networks is not None:
        if config.evaluation.hard_facing is not None:
            metrics["hard_starts"] = hard_starts(config, parts, networks, context, eps)
        for radius in config.calibration.eps_values:
            if radius == eps:  # the main threshold: measured above
                measured = metrics["variants"]["anysafe"]
            else:
                confusion = grid_confusion(anysafe, parts, networks, context, radius)
                rollouts, _ = closed_loop(config, anysafe, parts, networks, context, radius)
                measured = {**confusion.summary(), **rollouts}
            metrics["calibration"][str(radius)] = {"delta": context.thresholds[radius], **measured}
        metrics["figures"] = figures(config, parts, networks, context)
    for radius in config.calibration.eps_values:  # the calibrated set on evaluation pairs
        metrics["calibration"].setdefault(str(radius), {"delta": context.thresholds[radius]})
        metrics["calibration"][str(radius)].update(
            failure_set_recall(parts.margin, context, radius),
            coverage_target=1 - config.calibration.alpha,
        )
    # Measured last, so that the numbers above come out as they always have.
    metrics["references"] = {
        name: closed_loop(config, anysafe, parts, None, context, eps, task_policy=policy)[0]
        for name, policy in (
            ("straight", ConstantTurnPolicy(0.0)),
            ("hard_left", ConstantTurnPolicy(1.0)),
        )
    }
    for name, (its_parts, _) in loaded.items():
        own_alone = alone
        if name != "anysafe":  # a variant with its own constraints has its own reference
            own_alone = closed_loop(config, VARIANTS[name], its_parts, None, context, eps)[1]
        metrics["variants"][name]["rescue_rate"] = rescue_rate(results[name], own_alone)
    if "anysafe" in loaded and config.evaluation.fallback_candidates:
        metrics["actor_fallback"] = actor_fallback(config, *loaded["anysafe"], context, eps, alone)
    metrics.update(
        run_dir=str(config.run_dir),
        table_i=list(TABLE_I),
        table_ii=list(TABLE_II),
        protocol=(
            f"{len(context.centres)} constraints from held-out test images, "
            f"{config.evaluation.grid_resolution}x{config.evaluation.grid_resolution} xy grid "
            f"of [-{config.evaluation.half_width}, {config.evaluation.half_width}]^2 at "
            f"{config.evaluation.headings} headings (k pi/4), images rendered and encoded; "
            f"{config.evaluation.rollouts} closed-loop rollouts from ground-truth-safe starts "
            "under a pursuit task policy, latents tracked from the real images every step, "
            f"switch margin {config.evaluation.switch_margin}; {fallback_description(config)}."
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
