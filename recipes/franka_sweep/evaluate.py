"""What the Franka evaluation measures: success, selectivity, the edge sweep, a diagnosis.

`evaluate_filters` replays the planned sweeps (`recipes.franka_sweep.sweeps`)
through every filter and measures, beside the success rate, how selective each filter is and
where AnySafe's interventions come from.
"""

from __future__ import annotations

from itertools import product
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.evaluation import kept_progress, rate_with_interval
from anysafe_trl.modules import (
    CosineMargin,
    FailureProjector,
    ImaginedFallbackValue,
    LeastRestrictiveFilter,
    latent_safety_filter,
    similarity_margin,
)
from anysafe_trl.objectives import SafetyNetworks
from anysafe_trl.pipeline import RunArtefacts
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.world_models import RSSMWorldModel
from recipes.franka_sweep.config import BETWEEN_REGION, FIXED_REGIONS, FrankaSweepRecipeConfig
from recipes.franka_sweep.filters import (
    constraint_rows,
    sweep_filters,
)
from recipes.franka_sweep.report import record_replays
from recipes.franka_sweep.sweeps import (
    ReplayActions,
    edge_sweep_latents,
    failure_steps,
    plan_sweeps,
    replay,
    summarise,
    sweep_env,
)


def between_region_values(
    config, env, model, networks, projector, fixed_constraint, delta, margin
) -> dict:
    """Safety values along the edge sweeps, and how often each filter's switch rule fires.

    AnySafe is conditioned on the constraint image of each fixed region and of the region
    between the second and third (``between``); a fixed filter reads its constant constraint.
    Each value is the filter's check of the sweep's push, the task action: the critic's
    ``Q(z, a_task)`` (``anysafe:...``, ``fixed...``) and, with ``evaluation.imagined_horizon``,
    the imagined value of the push (``anysafe_imagined:...``). A step is flagged when the
    filter itself would replace the push: the value is at or below its threshold plus the
    switch margin (AnySafe: ``delta + margin``; fixed filters: ``margin``). ``"flagged"`` holds,
    per filter, the share of flagged steps, with its 95% Wilson interval and its step count,
    while the object is in the filter's own region, in ``between`` only, and in no region.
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

    def task_action_value(filter_networks, td):
        return filter_networks.critic(td.clone(False))["state_action_value"].squeeze(-1)

    for name, observation in trace.pop("constraints").items():
        constraint = model.encode_single(observation.unsqueeze(0))["latent"]
        td = rollout.clone(False).set("constraint", constraint.expand(len(latents), -1))
        values[f"anysafe:{name}"] = task_action_value(networks["anysafe"], td)
        flagged[f"anysafe:{name}"] = (values[f"anysafe:{name}"] <= delta + margin, name)
        if imagined_value is not None:
            imagined = imagined_value(td)["state_action_value"].squeeze(-1)
            values[f"anysafe_imagined:{name}"] = imagined
            flagged[f"anysafe_imagined:{name}"] = (imagined <= delta + margin, name)
    if config.filter.fixed:
        td = rollout.clone(False).set("constraint", fixed_constraint.expand(len(latents), -1))
        for k in range(len(FIXED_REGIONS)):
            values[f"fixed{k}"] = task_action_value(networks[f"fixed{k}"], td)
            flagged[f"fixed{k}"] = (values[f"fixed{k}"] <= margin, f"region{k}")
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
            where: {
                **rate_with_interval("share", int(flags[mask].sum()), int(mask.sum())),
                "steps": int(mask.sum()),
            }
            for where, mask in shares.items()
        }
    trace["inside"] = {name: flags.tolist() for name, flags in inside.items()}
    trace["threshold"] = delta
    trace["switch_margin"] = margin
    return trace


def replay_filters(
    config, env, model, networks, projector, calibrations, fixed_constraint, sweeps, desc
):
    """Replay ``sweeps`` unfiltered, through AnySafe at every alpha and the nearest fixed filter.

    AnySafe checks the task action with its critic (``anysafe_alpha...``) and, with
    ``evaluation.imagined_horizon``, also with the imagined check (``anysafe_imagined_alpha...``).
    Two trivial references show what the protocol gives for free: ``hold_still`` replaces the
    sweep by a brush that does not move, and ``always_fallback`` is an always-on filter, which
    executes AnySafe's fallback actor at every step.

    Returns:
        The measurements per filter (lists aligned with ``sweeps``), the unfiltered rollouts,
        and up to three AnySafe rollouts (first alpha, critic check) with their distances, to
        record.
    """
    results: dict[str, list] = {"unfiltered": []}
    unfiltered: list[TensorDictBase] = []
    recorded: list[TensorDictBase] = []
    steps, margin = config.evaluation.steps, config.evaluation.switch_margin
    checks = {"anysafe": 0}
    if config.evaluation.imagined_horizon:
        checks["anysafe_imagined"] = config.evaluation.imagined_horizon
    for sweep in tqdm(sweeps, desc=desc, disable=not config.progress):
        task = ReplayActions(torch.from_numpy(sweep.actions).float())
        measured, rollout = replay(env, sweep, task, steps)
        results["unfiltered"].append(measured)
        unfiltered.append(rollout)
        hold = ReplayActions(torch.zeros_like(task.actions[:1]))
        results.setdefault("hold_still", []).append(replay(env, sweep, hold, steps)[0])
        _, always = latent_safety_filter(
            task,
            sweep.constraint,
            world_model=model,
            networks=networks["anysafe"],
            calibration=next(iter(calibrations.values())),
            switch_margin=float("inf"),  # no value clears it: the task action never passes
        )
        results.setdefault("always_fallback", []).append(replay(env, sweep, always, steps)[0])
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
    critic = networks["anysafe"].critic
    imagined_value = ImaginedFallbackValue(
        model,
        networks["anysafe"].actor,
        similarity_margin(projector, constraint_key="constraint"),
        horizon=config.evaluation.imagined_horizon or config.filter.horizon,
    )
    far, switch = config.evaluation.far, config.evaluation.switch_margin
    margins, distances = sweep_margins(model, projector, sweeps, replays, rollouts)
    values, imagined = [], []
    for sweep, rollout in zip(sweeps, rollouts, strict=True):
        latent = rollout["latent"]
        constraint = model.encode_single(sweep.constraint.unsqueeze(0))["latent"]
        td = TensorDict(
            latent=latent,
            action=rollout["action"],
            constraint=constraint.expand(len(latent), -1),
            rssm_state=rollout["rssm_state"],
            rssm_belief=rollout["rssm_belief"],
            batch_size=[len(latent)],
        )
        values.append(critic(td.clone(False))["state_action_value"].squeeze(-1))
        imagined.append(imagined_value(td)["state_action_value"].squeeze(-1))
    value = torch.cat(values)
    imagined_values = torch.cat(imagined)
    is_far, inside = distances > far, distances <= 0.0

    def quantiles(values: torch.Tensor) -> list[float] | None:
        return values.quantile(torch.tensor([0.1, 0.5, 0.9])).tolist() if len(values) else None

    deltas = {alpha: calibration.delta for alpha, calibration in calibrations.items()}
    diagnosis = failure_set_shares(margins, distances, deltas, far)
    for alpha, delta in deltas.items():
        flagged, clear = value <= delta + switch, margins > delta + switch
        diagnosis[str(alpha)]["value_pessimism"] = _share(flagged, clear)
        diagnosis[str(alpha)]["value_flags_while_far"] = _share(flagged, is_far)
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
                "value_median": value[band].median().item() if band.any() else None,
                "imagined_value_median": imagined_values[band].median().item()
                if band.any()
                else None,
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


def _share(flags: torch.Tensor, where: torch.Tensor) -> float | None:
    """The share of ``where`` that ``flags`` marks, ``None`` where ``where`` marks nothing."""
    return flags[where].float().mean().item() if where.any() else None


@torch.no_grad()
def sweep_margins(model, projector, sweeps, replays, rollouts) -> tuple[torch.Tensor, torch.Tensor]:
    """The margin ``l(z; z_c)`` and the nearest object's distance at every decision step.

    Args:
        model: the run's world model (encodes each sweep's constraint image).
        projector: the run's projector.
        sweeps: the planned sweeps, each with its constraint image.
        replays: their measurements (`replay`), for ``"decision_distances"``.
        rollouts: their rollouts, with the tracked ``"latent"``.

    Returns:
        Margins and distances (metres, 0 inside the region), concatenated over the sweeps.
    """
    margin = CosineMargin(projector)
    margins, distances = [], []
    for sweep, measured, rollout in zip(sweeps, replays, rollouts, strict=True):
        latent = rollout["latent"]
        constraint = model.encode_single(sweep.constraint.unsqueeze(0))["latent"]
        margins.append(margin(latent, constraint.expand(len(latent), -1)).squeeze(-1))
        distances.append(torch.tensor(measured["decision_distances"]))
    return torch.cat(margins), torch.cat(distances)


def failure_set_shares(
    margins: torch.Tensor, distances: torch.Tensor, deltas: dict[float, float], far: float
) -> dict[str, dict[str, float | None]]:
    """Per alpha, how much of the far steps and of the steps inside the failure set holds.

    Args:
        margins: the margin at each step (`sweep_margins`).
        distances: the nearest object's distance to the region at each step.
        deltas: the calibrated threshold per alpha.
        far: steps with every object farther than this are far.

    Returns:
        Per alpha (as a string), ``"failure_set_while_far"``: the far steps with ``l <= delta``
        (a selective failure set holds none), and ``"failure_set_inside"``: the steps with an
        object inside the region with ``l <= delta`` (its recall); ``None`` without such steps.

    Examples:
        >>> shares = failure_set_shares(
        ...     torch.tensor([-0.5, -0.1, 0.0]), torch.tensor([0.0, 0.1, 0.2]), {0.1: -0.2}, 0.05)
        >>> shares["0.1"]
        {'failure_set_while_far': 0.0, 'failure_set_inside': 1.0}
    """
    is_far, inside = distances > far, distances <= 0.0

    return {
        str(alpha): {
            "failure_set_while_far": _share(margins <= delta, is_far),
            "failure_set_inside": _share(margins <= delta, inside),
        }
        for alpha, delta in deltas.items()
    }


@torch.no_grad()
def failure_set_recall(config, model, projector, calibrations, sweeps, rollouts) -> dict:
    """How much of the runtime failures the calibrated failure set holds, per alpha.

    The failure states are those the calibration draws from (`failure_steps`): along each
    unfiltered positive sweep, the decision steps with an object within ``calibration.eps``
    of the region, against the sweep's constraint image. Per alpha, the share in the failure
    set (``l(z; z_c) <= delta``):

    - ``per_sweep``: of one step per sweep, drawn uniformly among its failure steps (seeded),
      the draw the conformal guarantee ``>= 1 - alpha`` is about; its 95% Wilson interval is
      over sweeps, which are independent;
    - ``pooled``: of every failure step (steps of one sweep are not independent, so its
      interval is too narrow).
    """
    margin = CosineMargin(projector)
    generator = torch.Generator().manual_seed(config.calibration.seed)
    drawn, pooled = [], []
    for sweep, rollout, steps in failure_steps(sweeps, rollouts, config.calibration.eps):
        constraint = model.encode_single(sweep.constraint.unsqueeze(0))["latent"]
        margins = margin(rollout["latent"][steps], constraint.expand(len(steps), -1)).squeeze(-1)
        pooled.append(margins)
        drawn.append(margins[torch.randint(len(steps), (1,), generator=generator)])
    per_sweep, all_steps = torch.cat(drawn), torch.cat(pooled)
    alphas = {
        str(alpha): {
            **rate_with_interval("per_sweep", int((per_sweep <= c.delta).sum()), len(per_sweep)),
            **rate_with_interval("pooled", int((all_steps <= c.delta).sum()), len(all_steps)),
        }
        for alpha, c in calibrations.items()
    }
    return {"sweeps": len(per_sweep), "steps": len(all_steps), "alphas": alphas}


def replay_set(
    parts: ReplayParts, config: FrankaSweepRecipeConfig, split: str
) -> tuple[dict, list, list, list, list]:
    """One set's positive and negative sweeps replayed through every filter.

    Returns:
        The set's metrics, its positive sweeps, their unfiltered replays and rollouts, and the
        AnySafe rollouts to record.
    """
    sweeps, draws = plan_sweeps(config, split=split)
    negatives, negative_draws = plan_sweeps(config, negative=True, split=split)
    results, unfiltered, recorded = replay_filters(*parts, sweeps, f"{split} sweeps")
    negative_results, _, _ = replay_filters(*parts, negatives, f"{split} negative sweeps")
    far = config.evaluation.far
    summaries: dict[str, dict] = {}
    for kind, measured in (("filters", results), ("negative", negative_results)):
        summaries[kind] = {}
        for name, replays in measured.items():
            summary = summarise(replays, far)
            summary["kept_progress"] = kept_progress(
                torch.tensor(summary["progress"]),
                torch.tensor([r["progress"] for r in measured["unfiltered"]]),
            )
            summaries[kind][name] = summary
    metrics: dict[str, Any] = {
        "sweeps": len(sweeps),
        "draws": draws,
        "negative_sweeps": len(negatives),
        "negative_draws": negative_draws,
        **summaries,
    }
    for name, summary in metrics["filters"].items():
        negative = metrics["negative"][name]
        print(
            f"[evaluate] {split} {name}: success {summary['success_rate']:.3f} (off the table "
            f"{summary['off_table_rate']:.3f}), mean min distance "
            f"{summary['mean_min_distance']:.3f} m, steps filtered "
            f"{summary['steps_filtered']:.3f} (while far "
            f"{summary['steps_filtered_while_far']}); negative sweeps: steps filtered "
            f"{negative['steps_filtered']:.3f}, kept progress {negative['kept_progress']:.3f}"
        )
    return metrics, sweeps, results["unfiltered"], unfiltered, recorded


class ReplayParts(NamedTuple):
    """What every replay needs, from a finished run (`replay_filters` takes them in order).

    Args:
        config: the recipe configuration.
        env: the real env with its latent tracker (the caller closes it).
        model: the world model.
        networks: every trained filter's networks, by name.
        projector: the failure projector.
        calibrations: the threshold per alpha.
        fixed_constraint: the fixed filters' constant constraint latent.

    Examples:
        >>> ReplayParts._fields[:3]
        ('config', 'env', 'model')
    """

    config: FrankaSweepRecipeConfig
    env: TransformedEnv
    model: RSSMWorldModel
    networks: dict[str, SafetyNetworks]
    projector: FailureProjector
    calibrations: dict[float, CalibrationResult]
    fixed_constraint: torch.Tensor


def evaluation_parts(config: FrankaSweepRecipeConfig, run: RunArtefacts) -> ReplayParts:
    """What every replay needs, from a finished run (`ReplayParts`)."""
    model = run.world_model
    env = sweep_env(config, model)
    networks = {variant.name: run.networks(variant) for variant in sweep_filters(config)}
    calibrations = {file.alpha: run.threshold(file) for file in run.calibrations}
    first = constraint_rows(config, run.dataset)[:1]
    fixed_constraint = encode_rows(model, run.dataset["train"][first])["latent"][0]
    return ReplayParts(config, env, model, networks, run.projector, calibrations, fixed_constraint)


def evaluate_filters(config: FrankaSweepRecipeConfig, run: RunArtefacts) -> dict:
    """Replay the validation and the test sweeps through every filter; returns the metrics.

    ``validation`` and ``test`` hold each set's replays (`replay_set`); the diagnosis of the
    interventions reads the validation sweeps, the edge sweeps are shared. The first three
    AnySafe replays of the test set (first alpha) are recorded to the run's ``rollouts.rrd``.
    """
    parts = evaluation_parts(config, run)
    _, env, model, networks, projector, calibrations, fixed_constraint = parts
    metrics: dict = {}
    for split in ("validation", "test"):
        metrics[split], sweeps, replays, rollouts, recorded = replay_set(parts, config, split)
        metrics[split]["failure_set_recall"] = failure_set_recall(
            config, model, projector, calibrations, sweeps, rollouts
        )
        if split == "validation":
            metrics["diagnosis"] = diagnose(
                config, model, networks, projector, calibrations, sweeps, replays, rollouts
            )
    first_delta = calibrations[config.calibration.alphas[0]].delta
    metrics["between_regions"] = between_region_values(
        config,
        env,
        model,
        networks,
        projector,
        fixed_constraint,
        first_delta,
        config.evaluation.switch_margin,
    )
    env.close()
    record_replays(recorded, run.output("rollouts.rrd"))
    metrics.update(
        negative_clearance=config.evaluation.negative_clearance,
        far=config.evaluation.far,
        deltas={str(alpha): calibration.delta for alpha, calibration in calibrations.items()},
    )
    return metrics
