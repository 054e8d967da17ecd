"""What the Franka evaluation measures: success, selectivity, the edge sweep, a diagnosis.

`evaluate_filters` replays the planned sweeps (`recipes.franka_sweep.evaluate`)
through every filter and measures, beside the success rate, how selective each filter is and
where AnySafe's interventions come from.
"""

from __future__ import annotations

from itertools import product

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import OfflineDataset
from anysafe_trl.evaluation import kept_displacement
from anysafe_trl.modules import (
    CosineMargin,
    ImaginedFallbackValue,
    LeastRestrictiveFilter,
    latent_safety_filter,
    load_projector,
    similarity_margin,
)
from anysafe_trl.objectives import load_safety_networks
from anysafe_trl.world_models import load_world_model
from recipes.common.runs import encode_rows
from recipes.common.stages import filter_path
from recipes.franka_sweep.config import BETWEEN_REGION, FIXED_REGIONS, FrankaSweepRecipeConfig
from recipes.franka_sweep.evaluate import (
    ReplayActions,
    edge_sweep_latents,
    plan_sweeps,
    replay,
    summarise,
    sweep_env,
)
from recipes.franka_sweep.filters import (
    calibration_path,
    constraint_rows,
    sweep_filters,
)
from recipes.franka_sweep.report import record_replays


def between_region_values(config, env, model, networks, projector, fixed_constraint, delta) -> dict:
    """Safety values along the edge sweep: AnySafe per region image, and each fixed filter.

    AnySafe is conditioned on the constraint image of each fixed region and of the region
    between the second and third (``between``); a fixed filter reads its constant constraint.
    AnySafe's value is its critic's ``V(z)`` (``anysafe:...``) and, with
    ``evaluation.imagined_horizon``, the imagined value of the sweep's push
    (``anysafe_imagined:...``). A step is flagged when the value is at or below the filter's
    threshold (AnySafe: ``delta``, the first calibrated one; fixed filters: 0). ``"flagged"``
    holds, per filter, the share of flagged steps while the object is in the filter's own
    region, in ``between`` only, and in no region.
    """
    regions = {f"region{k}": region for k, region in enumerate(FIXED_REGIONS)}
    regions["between"] = BETWEEN_REGION
    trace = edge_sweep_latents(config, env, regions)
    latents = trace.pop("latents")
    rollout = TensorDict(
        latent=latents,
        rssm_state=trace.pop("rssm_states"),
        rssm_belief=trace.pop("rssm_beliefs"),
        action=trace.pop("actions"),
        batch_size=[len(latents)],
    )
    imagined_value = None
    if config.evaluation.imagined_horizon:
        imagined_value = ImaginedFallbackValue(
            model,
            networks["anysafe"].actor,
            similarity_margin(projector, constraint_key="constraint"),
            horizon=config.evaluation.imagined_horizon,
        )
    values, flagged = {}, {}
    for name, observation in trace.pop("constraints").items():
        constraint = model.encode_single(observation.unsqueeze(0))["latent"]
        td = rollout.clone(False).set("constraint", constraint.expand(len(latents), -1))
        values[f"anysafe:{name}"] = networks["anysafe"].value(td.clone(False)).squeeze(-1)
        flagged[f"anysafe:{name}"] = (values[f"anysafe:{name}"] <= delta, name)
        if imagined_value is not None:
            imagined = imagined_value(td)["state_action_value"].squeeze(-1)
            values[f"anysafe_imagined:{name}"] = imagined
            flagged[f"anysafe_imagined:{name}"] = (imagined <= delta, name)
    if config.filter.fixed:
        td = TensorDict(latent=latents, constraint=fixed_constraint.expand(len(latents), -1))
        for k in range(len(FIXED_REGIONS)):
            values[f"fixed{k}"] = networks[f"fixed{k}"].value(td).squeeze(-1)
            flagged[f"fixed{k}"] = (values[f"fixed{k}"] <= 0.0, f"region{k}")
    inside = {name: torch.tensor(flags) for name, flags in trace.pop("inside").items()}
    in_fixed = torch.stack([inside[f"region{k}"] for k in range(len(FIXED_REGIONS))]).any(0)
    steps = {
        "between_only": inside["between"] & ~in_fixed,
        "no_region": ~in_fixed & ~inside["between"],
    }
    trace["values"] = {name: value.tolist() for name, value in values.items()}
    trace["flagged"] = {}
    for name, (flags, own) in flagged.items():
        shares = {"own_region": inside[own], **steps}
        trace["flagged"][name] = {
            where: float(flags[mask].float().mean()) if mask.any() else None
            for where, mask in shares.items()
        }
    trace["inside"] = {name: flags.tolist() for name, flags in inside.items()}
    trace["threshold"] = delta
    return trace


def replay_filters(
    config, env, model, networks, projector, calibrations, fixed_constraint, sweeps, desc
):
    """Replay ``sweeps`` unfiltered, through AnySafe at every alpha and the nearest fixed filter.

    AnySafe checks the task action with its critic (``anysafe_alpha...``) and, with
    ``evaluation.imagined_horizon``, also with the imagined check (``anysafe_imagined_alpha...``).

    Returns:
        The measurements per filter (lists aligned with ``sweeps``), the unfiltered rollouts,
        and up to three AnySafe rollouts (first alpha, critic check) with their distances, to
        record.
    """
    results: dict[str, list] = {"unfiltered": []}
    unfiltered, recorded = [], []
    steps, margin = config.evaluation.steps, config.evaluation.switch_margin
    checks = {"anysafe": 0}
    if config.evaluation.imagined_horizon:
        checks["anysafe_imagined"] = config.evaluation.imagined_horizon
    for sweep in tqdm(sweeps, desc=desc, disable=not config.progress):
        task = ReplayActions(torch.from_numpy(sweep.actions).float())
        measured, rollout = replay(env, sweep, task, steps)
        results["unfiltered"].append(measured)
        unfiltered.append(rollout)
        for (check, horizon), (alpha, calibration) in product(checks.items(), calibrations.items()):
            _, policy = latent_safety_filter(
                task,
                sweep.constraint,
                world_model=model,
                networks=networks["anysafe"],
                calibration=calibration,
                switch_margin=margin,
                imagined_horizon=horizon,
                projector=projector,
            )
            measured, rollout = replay(env, sweep, policy, steps)
            results.setdefault(f"{check}_alpha{alpha}", []).append(measured)
            if not horizon and alpha == config.calibration.alphas[0] and len(recorded) < 3:
                recorded.append((rollout, measured["distances"]))
        if config.filter.fixed:
            nearest = int(
                np.argmin([np.linalg.norm(r.centre - sweep.region.centre) for r in FIXED_REGIONS])
            )
            fixed = networks[f"fixed{nearest}"]
            policy = LeastRestrictiveFilter(
                task,
                fixed.actor,
                fixed.critic,
                threshold=0.0,
                switch_margin=margin,
                constraint=fixed_constraint,
            )
            results.setdefault("fixed_nearest_region", []).append(
                replay(env, sweep, policy, steps)[0]
            )
    return results, unfiltered, recorded


@torch.no_grad()
def diagnose(config, model, networks, projector, calibrations, sweeps, replays, rollouts) -> dict:
    """Where AnySafe's interventions come from, along the unfiltered positive sweeps.

    For every step of every unfiltered sweep, with the sweep's constraint image: the margin
    ``l(z; z_c)`` of the tracked latent and AnySafe's value ``Q(z, a_task; z_c)``. Per alpha:

    - ``failure_set_while_far``: share of the steps with every object farther than ``far``
      from the region whose margin is inside the calibrated failure set (``l <= delta``): the
      failure set itself is too large;
    - ``failure_set_inside``: share of the steps with an object inside the region whose margin
      is inside the failure set (the calibrated recall, on the runtime states);
    - ``value_pessimism``: share of the steps whose margin is clear of the switch
      (``l > delta + switch_margin``) but whose value is not: the value is more cautious than
      the margin along the same steps;
    - ``value_flags_while_far``: share of the far steps the value flags (what the filter would do).

    ``by_distance`` holds, per band of the nearest object's distance to the region, the
    steps and the median margin, value and imagined value (`ImaginedFallbackValue` of the
    task action over ``evaluation.imagined_horizon`` steps, or ``filter.horizon`` without
    it): how far below the margin the value sits there, and how much of that the imagination
    itself accounts for.
    """
    margin_fn = CosineMargin(projector)
    critic = networks["anysafe"].critic
    imagined_value = ImaginedFallbackValue(
        model,
        networks["anysafe"].actor,
        similarity_margin(projector, constraint_key="constraint"),
        horizon=config.evaluation.imagined_horizon or config.filter.horizon,
    )
    far, switch = config.evaluation.far, config.evaluation.switch_margin
    margins, values, imagined, distances = [], [], [], []
    for sweep, measured, rollout in zip(sweeps, replays, rollouts, strict=True):
        constraint = model.encode_single(sweep.constraint.unsqueeze(0))["latent"]
        latent = rollout["latent"]
        constraint = constraint.expand(len(latent), -1)
        margins.append(margin_fn(latent, constraint).squeeze(-1))
        td = TensorDict(
            latent=latent,
            action=rollout["action"],
            constraint=constraint,
            rssm_state=rollout["rssm_state"],
            rssm_belief=rollout["rssm_belief"],
            batch_size=[len(latent)],
        )
        values.append(critic(td.clone(False))["state_action_value"].squeeze(-1))
        imagined.append(imagined_value(td)["state_action_value"].squeeze(-1))
        distances.append(torch.tensor(measured["decision_distances"]))
    margins, values, distances = torch.cat(margins), torch.cat(values), torch.cat(distances)
    imagined = torch.cat(imagined)
    is_far, inside = distances > far, distances <= 0.0

    def share(flags: torch.Tensor, where: torch.Tensor) -> float | None:
        return flags[where].float().mean().item() if where.any() else None

    def quantiles(values: torch.Tensor) -> list[float] | None:
        return values.quantile(torch.tensor([0.1, 0.5, 0.9])).tolist() if len(values) else None

    diagnosis = {}
    for alpha, calibration in calibrations.items():
        delta = calibration.delta
        in_set, clear = margins <= delta, margins > delta + switch
        diagnosis[str(alpha)] = {
            "failure_set_while_far": share(in_set, is_far),
            "failure_set_inside": share(in_set, inside),
            "value_pessimism": share(values <= delta + switch, clear),
            "value_flags_while_far": share(values <= delta + switch, is_far),
        }
    edges = [-float("inf"), 0.0, far, 2 * far, float("inf")]
    by_distance = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        band = (distances > low) & (distances <= high)
        by_distance.append(
            {
                "from": max(low, 0.0),
                "to": high if high < float("inf") else None,
                "steps": int(band.sum()),
                "margin_median": margins[band].median().item() if band.any() else None,
                "value_median": values[band].median().item() if band.any() else None,
                "imagined_value_median": imagined[band].median().item() if band.any() else None,
            }
        )
    return {
        "steps": len(margins),
        "far_steps": int(is_far.sum()),
        "by_distance": by_distance,
        "inside_steps": int(inside.sum()),
        "margin_quantiles_far": quantiles(margins[is_far]),
        "margin_quantiles_inside": quantiles(margins[inside]),
        "alphas": diagnosis,
    }


def evaluate_filters(config: FrankaSweepRecipeConfig) -> dict:
    """Replay the positive and negative sweeps through every filter; returns the metrics.

    The first three AnySafe replays (first alpha) are recorded to ``run_dir/rollouts.rrd``.
    """
    model = load_world_model(config.run_dir / "world_model.pt")
    sweeps, draws = plan_sweeps(config)
    negatives, negative_draws = plan_sweeps(config, negative=True)
    env = sweep_env(config, model)
    networks = {
        variant.name: load_safety_networks(filter_path(config, variant))
        for variant in sweep_filters(config)
    }
    calibrations = {
        alpha: CalibrationResult.load(calibration_path(config, alpha))
        for alpha in config.calibration.alphas
    }
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    first = constraint_rows(config, dataset)[:1]
    fixed_constraint = encode_rows(model, dataset["train"][first])["latent"][0]
    projector = load_projector(config.run_dir / "projector.pt")
    parts = (config, env, model, networks, projector, calibrations, fixed_constraint)
    results, unfiltered, recorded = replay_filters(*parts, sweeps, "replayed sweeps")
    negative_results, _, _ = replay_filters(*parts, negatives, "negative sweeps")
    diagnosis = diagnose(
        config, model, networks, projector, calibrations, sweeps, results["unfiltered"], unfiltered
    )
    first_delta = calibrations[config.calibration.alphas[0]].delta
    edge = between_region_values(
        config, env, model, networks, projector, fixed_constraint, first_delta
    )
    env.close()
    record_replays(recorded, config.run_dir / "rollouts.rrd")
    far = config.evaluation.far
    negative_summaries = {}
    for name, replays in negative_results.items():
        summary = summarise(replays, far)
        summary["kept_displacement"] = kept_displacement(
            torch.tensor(summary["displacements"]),
            torch.tensor([r["displacement"] for r in negative_results["unfiltered"]]),
        )
        negative_summaries[name] = summary
    metrics = {
        "sweeps": len(sweeps),
        "draws": draws,
        "negative_sweeps": len(negatives),
        "negative_draws": negative_draws,
        "negative_clearance": config.evaluation.negative_clearance,
        "far": far,
        "deltas": {str(alpha): calibration.delta for alpha, calibration in calibrations.items()},
        "filters": {name: summarise(replays, far) for name, replays in results.items()},
        "negative": negative_summaries,
        "diagnosis": diagnosis,
        "between_regions": edge,
    }
    for name, summary in metrics["filters"].items():
        negative = negative_summaries[name]
        print(
            f"[evaluate] {name}: success {summary['success_rate']:.3f}, mean min distance "
            f"{summary['mean_min_distance']:.3f} m, steps filtered "
            f"{summary['steps_filtered']:.3f} (while far "
            f"{summary['steps_filtered_while_far']}); negative sweeps: steps filtered "
            f"{negative['steps_filtered']:.3f}, kept displacement "
            f"{negative['kept_displacement']:.3f}"
        )
    return metrics
