"""What the Dubins evaluation of every filter shares: constraints, grid, truths, thresholds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from anysafe_trl.data import DatasetError
from anysafe_trl.pipeline import RunArtefacts
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.tasks.dubins import (
    EulerAvoidSet,
    heading_slice_states,
)
from anysafe_trl.world_models import RSSMWorldModel
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.filters import (
    FIXED_CENTRE,
    DubinsFilterInputs,
    DubinsVariant,
    VariantParts,
    encode_states,
    filter_parts,
    state_features,
)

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


def thresholds(run: RunArtefacts) -> dict[float, float]:
    """Calibrated ``delta`` for each calibration radius of the run."""
    return {file.eps: run.threshold(file).delta for file in run.calibrations}


def calibration_name(config: DubinsRecipeConfig, eps: float) -> str:
    """File of the calibration at radius ``eps`` (the main one is ``calibration.pt``)."""
    return "calibration.pt" if eps == config.ground_truth.eps else f"calibration-eps{eps}.pt"


def evaluation_contexts(
    config: DubinsRecipeConfig, run: RunArtefacts, fixed_latent: torch.Tensor
) -> dict[str, EvaluationContext]:
    """The validation and the test set of the evaluation.

    Their constraints are held-out images of the dataset's ``val`` and ``test`` splits, each
    chosen with its own seed; the encoded grid, ground truths and thresholds are shared.
    """
    model, dataset = run.world_model, run.dataset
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
            thresholds=thresholds(run),
            split=split,
            seed=seeds[split],
        )
    return contexts


def load_run_context(
    config: DubinsRecipeConfig,
    run: RunArtefacts,
    variant: str = "anysafe",
    split: str = "validation",
) -> tuple[DubinsFilterInputs, EvaluationContext]:
    """The shared filter inputs and one evaluation set's context of a run.

    For diagnostics, which look at the validation set unless told otherwise. The inputs
    include what ``variant`` needs beyond them (Latent-Fix's failure classifier).
    """
    shared = filter_parts(config, run, (variant,))
    return shared, evaluation_contexts(config, run, shared.fixed_latent)[split]
