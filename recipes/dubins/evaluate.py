"""Evaluation of the trained filters with the paper's protocol (METHOD.md section 2)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import reduce
from operator import add

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from anysafe_trl.evaluation import (
    SafetyConfusion,
)
from anysafe_trl.objectives import SafetyNetworks
from anysafe_trl.pipeline import RunArtefacts
from anysafe_trl.tasks.dubins import (
    ConstantTurnPolicy,
    plot_heading_slices,
)
from recipes.dubins.closed_loop import (
    actor_fallback,
    closed_loop,
    example_rollouts,
    fallback_description,
    fallback_label,
    hard_starts,
    oracle_loop,
    refined_fallback,
    with_rescue,
)
from recipes.dubins.config import TABLE_I, TABLE_II, DubinsRecipeConfig
from recipes.dubins.context import (
    EvaluationContext,
    evaluation_contexts,
    grid_inputs,
    truth_radii,
    variant_constraints,
    variant_threshold,
)
from recipes.dubins.filters import (
    VARIANTS,
    DubinsVariant,
    VariantParts,
    build_variant,
    encode_states,
    filter_parts,
)
from recipes.dubins.report import calibrated_sets_figure, record_rollouts, trajectories_figure


@torch.no_grad()
def grid_values(
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
) -> torch.Tensor:
    """``[C, G]`` the actor's value ``V(z) = Q(z, pi(z))`` at every grid state, per constraint.

    The values do not depend on the failure radius: each radius's prediction compares them with
    its own threshold.
    """
    _, constraints = variant_constraints(variant, context)
    values = []
    for constraint in constraints:
        inputs = grid_inputs(parts, variant.privileged, context, constraint)
        values.append(networks.critic(networks.actor(inputs))["state_action_value"].squeeze(-1))
    return torch.stack(values)


@torch.no_grad()
def deployed_grid_values(
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    values: torch.Tensor,
    threshold: float,
    fallback: Callable[[TensorDictBase], TensorDictBase],
) -> torch.Tensor:
    """``values`` with the value of the deployed fallback's action where it can matter.

    A [`CriticRefinedActor`][anysafe_trl.modules.CriticRefinedActor] takes the actor's action
    or one the critic values higher, so where the actor's value is above ``threshold`` the
    deployed fallback's is too: only the grid states at or below it (or not finite) are
    evaluated again, through ``fallback``.
    """
    _, constraints = variant_constraints(variant, context)
    deployed = values.clone()
    for index, constraint in enumerate(constraints):
        again = ~(values[index] > threshold)
        if again.any():
            inputs = grid_inputs(parts, variant.privileged, context, constraint)[again]
            value = networks.critic(fallback(inputs))["state_action_value"].squeeze(-1)
            deployed[index, again] = value
    return deployed


def grid_confusions(
    variant: DubinsVariant,
    context: EvaluationContext,
    eps: float,
    predicted_safe: Sequence[torch.Tensor],
) -> list[SafetyConfusion]:
    """Each ``[C, G]`` prediction against the ground truth at ``eps``, summed over constraints.

    The truth of each constraint's grid is solved once for all the predictions.
    """
    truth = context.truths[eps]
    centres, _ = variant_constraints(variant, context)
    if len(centres) == 0:
        raise ValueError("grid_confusions: there is no constraint to evaluate.")
    labels = [truth.is_safe(context.grid_states, centre) for centre in centres]
    return [
        reduce(add, map(SafetyConfusion.from_labels, prediction, labels))
        for prediction in predicted_safe
    ]


def grid_confusion(
    variant: DubinsVariant,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
    eps: float,
) -> SafetyConfusion:
    """Predicted against true safety, ``V(z) > delta`` on the grid, summed over the constraints."""
    values = grid_values(variant, parts, networks, context)
    threshold = variant_threshold(variant, context, eps)
    return grid_confusions(variant, context, eps, [values > threshold])[0]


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
    values = {}
    for name, (parts, networks) in loaded.items():
        variant = VARIANTS[name]
        values[name] = grid_values(variant, parts, networks, context)
        threshold = variant_threshold(variant, context, eps)
        predicted = [values[name] > threshold]
        if refined:
            fallback = refined_fallback(config, networks)
            deployed = deployed_grid_values(
                variant, parts, networks, context, values[name], threshold, fallback
            )
            predicted.append(deployed > threshold)
        confusion, *deployed_confusion = grid_confusions(variant, context, eps, predicted)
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
            measured["deployed_grid"] = deployed_confusion[0].summary()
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
                threshold = variant_threshold(anysafe, context, radius)
                [confusion] = grid_confusions(
                    anysafe, context, radius, [values["anysafe"] > threshold]
                )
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


def evaluate_filters(config: DubinsRecipeConfig, run: RunArtefacts) -> dict:
    """Every trained filter on the validation and the test episodes, with the references.

    Args:
        config: the recipe configuration.
        run: the run's artefacts (the dataset's ``val`` and ``test`` splits give the
            constraints; the figures are written beside them).

    Returns:
        ``validation`` and ``test``: the metrics of [`evaluate_set`][] on each set of
        episodes; the figures written to the run folder (from the test set) and the protocol.
        Every draw comes from a generator seeded for its own measurement (the constraints,
        the starts, the cars), none from torch's global one, so the order of the code cannot
        move a number.
    """
    shared = filter_parts(config, run, config.filter.selected())
    contexts = evaluation_contexts(config, run, shared.fixed_latent)
    loaded: dict[str, tuple[VariantParts, SafetyNetworks]] = {}
    for name in config.filter.selected():
        variant = VARIANTS[name]
        loaded[name] = (
            build_variant(config, variant, shared, run.projector),
            run.networks(variant),
        )
    anysafe_parts = (
        loaded["anysafe"][0]
        if "anysafe" in loaded
        else build_variant(config, VARIANTS["anysafe"], shared, run.projector)
    )
    metrics: dict = {
        split: evaluate_set(config, loaded, anysafe_parts, context)
        for split, context in tqdm(contexts.items(), desc="evaluate", disable=not config.progress)
    }
    metrics["figures"] = (
        figures(config, run, *loaded["anysafe"], contexts["test"]) if "anysafe" in loaded else []
    )
    settings = config.evaluation
    metrics.update(
        run_dir=str(run.run_dir),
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


def figures(
    config: DubinsRecipeConfig,
    run: RunArtefacts,
    parts: VariantParts,
    networks: SafetyNetworks,
    context: EvaluationContext,
) -> list[str]:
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
            path=run.output(name),
        )
        names.append(name)
    truths = {radius: context.truths[radius] for radius in config.calibration.eps_values}
    calibrated_sets_figure(
        truths,
        context.centres[0],
        value_of(context.constraint_latents[0]),
        context.thresholds,
        run.output("calibrated_sets.png"),
    )
    rollout = example_rollouts(config, VARIANTS["anysafe"], parts, networks, context, eps)
    trajectories_figure(rollout, eps, run.output("trajectories.png"))
    record_rollouts(rollout, run.output("rollouts.rrd"))
    return [*names, "calibrated_sets.png", "trajectories.png"]
