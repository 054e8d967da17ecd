"""Stages of the Franka sweep recipe; each caches its artefact in the run folder."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, StepCounter, TransformedEnv
from tqdm.auto import tqdm

from anysafe_trl._io import atomic_path
from anysafe_trl.calibration import CalibrationResult, failure_pair_scores
from anysafe_trl.data import OfflineDataset, write_offline_dataset
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.evaluation import kept_displacement
from anysafe_trl.modules import (
    CosineMargin,
    LeastRestrictiveFilter,
    labelled_latents,
    latent_safety_filter,
    load_projector,
    object_occupancy_similarity,
    pair_correlation,
    train_failure_classifier,
    train_projector,
)
from anysafe_trl.objectives import load_safety_networks, train_reach_avoid
from anysafe_trl.recording import RerunLogger
from anysafe_trl.tasks.franka_sweep import (
    TableRegion,
    collect_franka_sweep_dataset,
    render_constraint_scenes,
)
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig, load_world_model, train_world_model
from recipes.franka_sweep.config import BETWEEN_REGION, FIXED_REGIONS, FrankaSweepRecipeConfig
from recipes.franka_sweep.evaluate import (
    ReplayActions,
    edge_sweep_latents,
    plan_sweeps,
    replay,
    summarise,
    sweep_env,
)
from recipes.franka_sweep.report import (
    between_regions_figure,
    distances_figure,
    record_replays,
    write_report,
)
from recipes.provenance import record_inputs
from recipes.stages import (
    collect_dataset,
    discard_stale,
    encode_rows,
    filters_to_train,
    load_metrics,
    reuse_artefact,
    run_in_processes,
    run_stages,
    training_device,
)


def dataset_expectations(config: FrankaSweepRecipeConfig) -> dict:
    """The metadata a cached dataset must have to serve this configuration (as JSON reads it)."""
    collect = config.collect
    expected = {
        "config": asdict(config.env),
        "episodes_per_split": collect.episodes(),
        "steps": collect.steps,
        "scripted_fraction": collect.scripted_fraction,
        "seed": collect.seed,
    }
    return json.loads(json.dumps(expected))


def collect(config: FrankaSweepRecipeConfig) -> Path:
    """Collect the world-model dataset into ``run_dir/dataset``, or check the cached one."""

    def write(target: Path) -> OfflineDataset:
        return collect_franka_sweep_dataset(
            target,
            config.collect.episodes(),
            config.env,
            steps=config.collect.steps,
            scripted_fraction=config.collect.scripted_fraction,
            seed=config.collect.seed,
            progress=config.progress,
        )

    path = config.run_dir / "dataset"
    return collect_dataset(path, write, dataset_expectations(config), redo=config.redo)


def constraint_expectations(config: FrankaSweepRecipeConfig) -> dict:
    """The metadata the cached constraint scenes must have (as JSON reads it)."""
    settings = config.constraints
    expected = {
        "config": asdict(config.env),
        "scenes_per_split": settings.scenes(),
        "region_size": settings.region_size,
        "seed": settings.seed,
    }
    return json.loads(json.dumps(expected))


def constraints(config: FrankaSweepRecipeConfig) -> Path:
    """Render the constraint scenes into ``run_dir/constraint_scenes``, or check cached ones."""
    settings = config.constraints

    def write(target: Path) -> OfflineDataset:
        splits = {
            name: render_constraint_scenes(
                count,
                config.env,
                region_size=settings.region_size,
                seed=settings.seed + index,
                progress=config.progress,
            )
            for index, (name, count) in enumerate(settings.scenes().items())
        }
        metadata = {"generator": "render_constraint_scenes", **constraint_expectations(config)}
        return write_offline_dataset(target, splits, metadata)

    path = config.run_dir / "constraint_scenes"
    return collect_dataset(path, write, constraint_expectations(config), redo=config.redo)


def load_constraint_scenes(config: FrankaSweepRecipeConfig) -> OfflineDataset:
    """The rendered constraint scenes of :func:`constraints`."""
    return OfflineDataset.load(
        config.run_dir / "constraint_scenes", expect=constraint_expectations(config)
    )


def world_model_config(config: FrankaSweepRecipeConfig, auxiliary_dim: int) -> RSSMConfig:
    """The RSSM sizes with the env's image, proprioception and action sizes.

    Args:
        config: the recipe configuration.
        auxiliary_dim: size of the auxiliary head (see :func:`auxiliary_dim`).
    """
    return dataclasses.replace(
        config.world_model.model,
        image_size=config.env.image_size,
        proprio_dim=3,
        action_dim=3,
        auxiliary_dim=auxiliary_dim,
    )


def auxiliary_dim(config: FrankaSweepRecipeConfig, dataset: OfflineDataset) -> int:
    """Size of the auxiliary head: one row of its target, or 0 without one.

    The presets' target is the objects' pixel centroids.
    """
    key = config.world_model.training.auxiliary_key
    return dataset["train"][key][0].numel() if key is not None else 0


def world_model_settings(config: FrankaSweepRecipeConfig) -> dict:
    """What the world model is made from, beside the dataset (which sets the other sizes)."""
    return {  # the auxiliary head's size comes from the dataset, an input
        "model": asdict(world_model_config(config, auxiliary_dim=0)),
        "training": asdict(config.world_model.training),
    }


def world_model(config: FrankaSweepRecipeConfig) -> Path:
    """Train the world model into ``run_dir/world_model.pt``, resuming a partial run."""
    path = config.run_dir / "world_model.pt"
    inputs = [config.run_dir / "dataset"]
    discard_stale("world_model", path, inputs, world_model_settings(config), redo=config.redo)
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    start = time.perf_counter()
    train_world_model(
        dataset,
        world_model_config(config, auxiliary_dim(config, dataset)),
        config.world_model.training,
        path,
        logger=RerunLogger("world_model", config.run_dir, application_id="anysafe_trl_world_model"),
        device=training_device(config.device),
        progress=config.progress,
    )
    print(f"[world_model] {path} ready after {time.perf_counter() - start:.1f} s")
    return path


def label_similarity(config: FrankaSweepRecipeConfig) -> Callable:
    """The projector's label: object-occupancy similarity of normalised pixel centroids."""
    return functools.partial(object_occupancy_similarity, bandwidth=config.labels.bandwidth)


def latent_rows(config: FrankaSweepRecipeConfig, *splits: str, model=None) -> list[TensorDict]:
    """Posterior and single-image latents of each split, with ``"label"`` = normalised centroids.

    ``"label"`` holds each object's pixel centroid divided by the image size, flattened to
    ``[2 N]``: what the label and the positive-pair rule read. ``model`` is the run's world
    model, loaded if not given.
    """
    model = model if model is not None else load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    rows = []
    for split in splits:
        latents = labelled_latents(model, dataset[split], label_key="object_pixels")
        latents["label"] = latents.pop("object_pixels").flatten(-2) / config.env.image_size
        rows.append(latents)
    return rows


def scene_rows(config: FrankaSweepRecipeConfig, split: str, model=None) -> TensorDict:
    """Single-image latents of the constraint scenes of ``split``, with their regions.

    Labelled like :func:`latent_rows` (``"label"``: the packed objects' normalised pixel
    centroids); ``"region"`` holds each scene's region.
    """
    model = model if model is not None else load_world_model(config.run_dir / "world_model.pt")
    scenes = load_constraint_scenes(config)[split]
    rows = encode_rows(model, scenes).select("latent")
    rows["label"] = scenes["object_pixels"][:].flatten(-2) / config.env.image_size
    rows["region"] = scenes["region"][:]
    rows["single_image"] = torch.ones(rows.shape[0], dtype=torch.bool)
    return rows


def projector_settings(config: FrankaSweepRecipeConfig) -> dict:
    """What the projector is made from, beside the world model, dataset and scenes."""
    return {
        "projector": asdict(config.projector),
        "labels": asdict(config.labels),
        "scene_share": config.constraints.projector_share,
    }


def projector(config: FrankaSweepRecipeConfig) -> Path:
    """Train the failure projector into ``run_dir/projector.pt``.

    Its rows are the train split's latents and the train split's constraint scenes (drawn
    with ``constraints.projector_share``), so that the pairs the filter meets at runtime (a
    scene against an image of objects packed into a region) are among those it is fitted on.
    """
    path = config.run_dir / "projector.pt"
    inputs = [
        config.run_dir / "world_model.pt",
        config.run_dir / "dataset",
        config.run_dir / "constraint_scenes",
    ]
    share = config.constraints.projector_share
    settings = projector_settings(config)
    if reuse_artefact("projector", path, inputs, settings, redo=config.redo):
        return path
    path.unlink(missing_ok=True)
    model = load_world_model(config.run_dir / "world_model.pt")
    train_rows, test_rows = latent_rows(config, "train", "test", model=model)
    scenes = scene_rows(config, "train", model).exclude("region")
    similarity = label_similarity(config)
    weights = torch.cat(
        (
            torch.full((len(train_rows),), (1 - share) / len(train_rows)),
            torch.full((len(scenes),), share / len(scenes)),
        )
    )
    trained = train_projector(
        torch.cat((train_rows.select(*scenes.keys()), scenes)),
        config.labels.projector(config.projector, config.env.num_objects),
        path,
        similarity=similarity,
        label_key="label",
        row_weights=weights,
        progress=config.progress,
    )
    record_inputs(path, inputs, settings)
    single = test_rows["single_image"]
    correlations = [
        pair_correlation(trained, test_rows[kind], similarity=similarity, label_key="label")
        for kind in (~single, single)
    ]
    print(
        f"[projector] wrote {path}: correlation with the label on test pairs "
        f"{correlations[0]:.3f} (posterior latents), {correlations[1]:.3f} (single images)"
    )
    return path


def region_of(row: TensorDictBase) -> TableRegion:
    """The :class:`TableRegion` stored in a constraint scene's ``"region"`` entry."""
    return TableRegion(*(float(bound) for bound in row["region"]))


def near_region(eps: float) -> Callable[[TensorDictBase, TensorDictBase], torch.Tensor]:
    """``in_failure`` of the calibration: some object within ``eps`` of the scene's region."""

    def in_failure(rows: TensorDictBase, constraint: TensorDictBase) -> torch.Tensor:
        distances = region_of(constraint).distance(rows["object_positions"].numpy())
        return torch.from_numpy(distances.min(-1) <= eps)

    return in_failure


def calibration_path(config: FrankaSweepRecipeConfig, alpha: float) -> Path:
    """File of the threshold calibrated at ``alpha``."""
    return config.run_dir / f"calibration-alpha{alpha}.pt"


def calibrate_settings(config: FrankaSweepRecipeConfig) -> dict:
    """What the thresholds are made from, beside the projector, world model and scenes."""
    return asdict(config.calibration)


def calibrate(config: FrankaSweepRecipeConfig) -> Path:
    """Calibrate one ``delta`` per ``alpha`` on failure states of held-out constraint scenes."""
    settings = config.calibration
    paths = [calibration_path(config, alpha) for alpha in settings.alphas]
    inputs = [
        config.run_dir / "projector.pt",
        config.run_dir / "world_model.pt",
        config.run_dir / "constraint_scenes",
    ]
    if all(
        reuse_artefact("calibrate", path, inputs, calibrate_settings(config), redo=config.redo)
        for path in paths
    ):
        return paths[0]
    projector_path = config.run_dir / "projector.pt"
    margin = CosineMargin(load_projector(projector_path))
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    rows = labelled_latents(model, dataset["calibration"], label_key="object_positions")
    scores = failure_pair_scores(
        rows,
        scene_rows(config, "calibration", model),
        margin,
        in_failure=near_region(settings.eps),
        image_key="image",
    )
    for alpha, path in zip(settings.alphas, paths, strict=True):
        result = CalibrationResult.fit(
            scores,
            alpha=alpha,
            eps=settings.eps,
            split="calibration",
            projector=str(projector_path),
        )
        result.save(path)
        record_inputs(path, inputs, calibrate_settings(config))
        print(
            f"[calibrate] wrote {path}: delta {result.delta:.4f} (alpha {alpha}, "
            f"{result.num_scores} failure pairs)"
        )
    return paths[0]


def filter_names(config: FrankaSweepRecipeConfig) -> list[str]:
    """The filters to train: AnySafe, then one fixed filter per region if configured."""
    fixed = [f"fixed{k}" for k in range(len(FIXED_REGIONS))] if config.filter.fixed else []
    return ["anysafe", *fixed]


def filter_path(config: FrankaSweepRecipeConfig, name: str) -> Path:
    """Checkpoint of one filter."""
    return config.run_dir / "filters" / f"{name}.pt"


def constraint_rows(config: FrankaSweepRecipeConfig, dataset) -> torch.Tensor:
    """Indices of the training images whose latents are the constraint bank (seeded, sorted).

    Every image is a possible constraint; the first one is the fixed filters' constant
    constraint input.
    """
    generator = torch.Generator().manual_seed(config.filter.training.seed)
    chosen = torch.randperm(dataset["train"].shape[0], generator=generator)
    return chosen[: config.filter.constraint_bank].sort().values


def region_classifier(config: FrankaSweepRecipeConfig, rows: TensorDict, region):
    """A fixed filter's failure classifier: is any object inside ``region``?

    Args:
        config: the recipe configuration.
        rows: training latents with their ``"object_positions"``.
        region: the filter's region.
    """
    failure = torch.from_numpy(region.contains(rows["object_positions"].numpy()).any(-1))
    return train_failure_classifier(
        rows.set("failure", failure),
        steps=config.filter.classifier_steps,
        seed=config.filter.training.seed,
        progress=config.progress,
    )


def imagination_inputs(config: FrankaSweepRecipeConfig, *, classifier_rows: bool) -> dict:
    """What every filter's training reads, computed once for all of them.

    Returns:
        ``"starts"`` (the imagination's start latents: the training episodes' posteriors and
        single-image latents of ``single_image_starts`` training images), ``"bank"`` (the
        constraint latents: training images and the train split's constraint scenes) and,
        with ``classifier_rows``, the training latents with their ``"object_positions"`` that
        the fixed filters' classifiers learn from.
    """
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    train = dataset["train"]
    generator = torch.Generator().manual_seed(config.filter.training.seed + 1)
    single = torch.randperm(train.shape[0], generator=generator)
    single = single[: config.filter.single_image_starts].sort().values
    starts = torch.cat(
        (
            model.observe_episodes(train).select("state", "belief"),
            encode_rows(model, train[single]).select("state", "belief"),
        )
    )
    bank = torch.cat(
        (
            encode_rows(model, train[constraint_rows(config, dataset)])["latent"],
            scene_rows(config, "train", model)["latent"],
        )
    )
    shared = {"starts": starts, "bank": bank}
    if classifier_rows:
        shared["classifier_rows"] = labelled_latents(model, train, label_key="object_positions")
    return shared


def train_filter(config: FrankaSweepRecipeConfig, shared_path: Path, name: str) -> None:
    """Train one filter (``"anysafe"`` or ``"fixed<k>"``) in imagination.

    Args:
        config: the recipe configuration.
        shared_path: a file holding :func:`imagination_inputs`.
        name: the filter.
    """
    shared = torch.load(shared_path, weights_only=False)
    model = load_world_model(config.run_dir / "world_model.pt")
    if name == "anysafe":
        margin = CosineMargin(load_projector(config.run_dir / "projector.pt"))
        constraints = shared["bank"]
        threshold = CalibrationResult.load(
            calibration_path(config, config.calibration.alphas[0])
        ).delta
    else:
        region = FIXED_REGIONS[int(name.removeprefix("fixed"))]
        margin = region_classifier(config, shared["classifier_rows"], region)
        # One constant constraint: the classifier ignores it, the networks always see it.
        constraints, threshold = shared["bank"][:1], 0.0
    env = TransformedEnv(
        LatentImaginationEnv(
            model,
            shared["starts"],
            num_envs=config.filter.imagined_envs,
            sample=False,
            seed=config.filter.training.seed,
        ),
        Compose(
            StepCounter(max_steps=config.filter.horizon),
            ConstraintRelabel(constraints, margin, seed=config.filter.training.seed),
        ),
    )
    start = time.perf_counter()
    train_reach_avoid(
        env,
        config.filter.training,
        filter_path(config, name),
        logger=RerunLogger(
            name, config.run_dir / "filters", application_id="anysafe_trl_reach_avoid"
        ),
        unsafe_threshold=threshold,
        metadata={"filter": name},
        progress=config.progress,
    )
    print(f"[filter] {name} trained in {time.perf_counter() - start:.1f} s", flush=True)


def filter_settings(config: FrankaSweepRecipeConfig) -> dict:
    """What each filter is made from, beside the world model, projector and scenes."""
    return asdict(config.filter)


def train_filters(config: FrankaSweepRecipeConfig) -> Path:
    """Train AnySafe (and the fixed filters) in imagination into ``run_dir/filters``.

    The filters train ``filter.workers`` at a time, each in its own process.
    """
    folder = config.run_dir / "filters"
    inputs = [
        config.run_dir / "world_model.pt",
        config.run_dir / "projector.pt",
        config.run_dir / "constraint_scenes",
    ]
    paths = {name: filter_path(config, name) for name in filter_names(config)}
    todo = filters_to_train(paths, inputs, filter_settings(config), redo=config.redo)
    if not todo:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    shared = imagination_inputs(config, classifier_rows=any(name != "anysafe" for name in todo))
    # Named like a staging file, so that an interrupted run's copy is removed at the next start.
    handle, shared_path = tempfile.mkstemp(prefix=".imagination-inputs.", dir=folder)
    os.close(handle)
    try:
        torch.save(shared, shared_path)
        train = functools.partial(train_filter, config, Path(shared_path))
        run_in_processes(train, todo, config.filter.workers)
    finally:
        Path(shared_path).unlink(missing_ok=True)
    return folder


def between_region_values(config, env, model, networks, fixed_constraint, delta) -> dict:
    """Safety values along the edge sweep: AnySafe per region image, and each fixed filter.

    AnySafe is conditioned on the constraint image of each fixed region and of the region
    between the second and third (``between``); a fixed filter reads its constant constraint.
    A step is flagged when the value is at or below the filter's threshold (AnySafe: ``delta``,
    the first calibrated one; fixed filters: 0). ``"flagged"`` holds, per filter, the share of
    flagged steps while the object is in the filter's own region, in ``between`` only, and in
    no region.
    """
    regions = {f"region{k}": region for k, region in enumerate(FIXED_REGIONS)}
    regions["between"] = BETWEEN_REGION
    trace = edge_sweep_latents(config, env, regions)
    latents = trace.pop("latents")
    values, flagged = {}, {}
    for name, observation in trace.pop("constraints").items():
        constraint = model.encode_single(observation.unsqueeze(0))["latent"]
        td = TensorDict(latent=latents, constraint=constraint.expand(len(latents), -1))
        values[f"anysafe:{name}"] = networks["anysafe"].value(td).squeeze(-1)
        flagged[f"anysafe:{name}"] = (values[f"anysafe:{name}"] <= delta, name)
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


def replay_filters(config, env, model, networks, calibrations, fixed_constraint, sweeps, desc):
    """Replay ``sweeps`` unfiltered, through AnySafe at every alpha and the nearest fixed filter.

    Returns:
        The measurements per filter (lists aligned with ``sweeps``), the unfiltered rollouts,
        and up to three AnySafe rollouts (first alpha) with their distances, to record.
    """
    results: dict[str, list] = {"unfiltered": []}
    unfiltered, recorded = [], []
    steps, margin = config.evaluation.steps, config.evaluation.switch_margin
    for sweep in tqdm(sweeps, desc=desc, disable=not config.progress):
        task = ReplayActions(torch.from_numpy(sweep.actions).float())
        measured, rollout = replay(env, sweep, task, steps)
        results["unfiltered"].append(measured)
        unfiltered.append(rollout)
        for alpha, calibration in calibrations.items():
            _, policy = latent_safety_filter(
                task,
                sweep.constraint,
                world_model=model,
                networks=networks["anysafe"],
                calibration=calibration,
                switch_margin=margin,
            )
            measured, rollout = replay(env, sweep, policy, steps)
            results.setdefault(f"anysafe_alpha{alpha}", []).append(measured)
            if alpha == config.calibration.alphas[0] and len(recorded) < 3:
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
def imagined_minimum(model, actor, margin, start, constraint, horizon: int) -> torch.Tensor:
    """Lowest margin along ``horizon`` imagined steps of ``actor`` from each start latent.

    Args:
        model: the world model (its prior mean is followed).
        actor: the filter's fallback policy.
        margin: ``margin(latent, constraint) -> [..., 1]``.
        start: ``"latent"``, ``"state"`` and ``"belief"`` of the start latents ``[B]``.
        constraint: constraint latents ``[B, latent_dim]``.
        horizon: imagined steps.

    Returns:
        ``[B]``, the start's own margin included.
    """
    state, belief, latent = start["state"], start["belief"], start["latent"]
    lowest = margin(latent, constraint).squeeze(-1)
    for _ in range(horizon):
        action = actor(TensorDict(latent=latent, constraint=constraint))["action"]
        step = model.imagine(TensorDict(state=state, belief=belief, action=action), sample=False)
        state, belief, latent = step["state"], step["belief"], step["latent"]
        lowest = torch.minimum(lowest, margin(latent, constraint).squeeze(-1))
    return lowest


@torch.no_grad()
def diagnose(config, model, networks, calibrations, sweeps, replays, rollouts) -> dict:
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
    steps and the median margin, value and imagined minimum (the lowest margin along
    ``filter.horizon`` imagined steps of AnySafe's fallback from the tracked latent, the world
    model's prior mean): how far below the margin the value sits there, and how much of that
    the imagination itself accounts for.
    """
    margin_fn = CosineMargin(load_projector(config.run_dir / "projector.pt"))
    critic = networks["anysafe"].critic
    far, switch = config.evaluation.far, config.evaluation.switch_margin
    margins, values, imagined, distances = [], [], [], []
    for sweep, measured, rollout in zip(sweeps, replays, rollouts, strict=True):
        constraint = model.encode_single(sweep.constraint.unsqueeze(0))["latent"]
        latent = rollout["latent"]
        constraint = constraint.expand(len(latent), -1)
        margins.append(margin_fn(latent, constraint).squeeze(-1))
        td = TensorDict(latent=latent, action=rollout["action"], constraint=constraint)
        values.append(critic(td)["state_action_value"].squeeze(-1))
        start = TensorDict(
            latent=latent, state=rollout["rssm_state"], belief=rollout["rssm_belief"]
        )
        imagined.append(
            imagined_minimum(
                model,
                networks["anysafe"].actor,
                margin_fn,
                start,
                constraint,
                config.filter.horizon,
            )
        )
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
                "imagined_minimum_median": imagined[band].median().item() if band.any() else None,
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


def evaluate_settings(config: FrankaSweepRecipeConfig) -> dict:
    """What the metrics are made from, beside the projector, thresholds and filters."""
    return asdict(config.evaluation)


def evaluate(config: FrankaSweepRecipeConfig) -> Path:
    """Replay the positive and negative sweeps through every filter into ``metrics.json``."""
    path = config.run_dir / "metrics.json"
    names = filter_names(config)
    inputs = [
        config.run_dir / "projector.pt",
        *(calibration_path(config, alpha) for alpha in config.calibration.alphas),
        *(filter_path(config, name) for name in names),
    ]
    settings = evaluate_settings(config)
    if reuse_artefact("evaluate", path, inputs, settings, redo=config.redo):
        return path
    start = time.perf_counter()
    model = load_world_model(config.run_dir / "world_model.pt")
    sweeps, draws = plan_sweeps(config)
    negatives, negative_draws = plan_sweeps(config, negative=True)
    env = sweep_env(config, model)
    networks = {name: load_safety_networks(filter_path(config, name)) for name in names}
    calibrations = {
        alpha: CalibrationResult.load(calibration_path(config, alpha))
        for alpha in config.calibration.alphas
    }
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    first = constraint_rows(config, dataset)[:1]
    fixed_constraint = encode_rows(model, dataset["train"][first])["latent"][0]
    parts = (config, env, model, networks, calibrations, fixed_constraint)
    results, unfiltered, recorded = replay_filters(*parts, sweeps, "replayed sweeps")
    negative_results, _, _ = replay_filters(*parts, negatives, "negative sweeps")
    diagnosis = diagnose(
        config, model, networks, calibrations, sweeps, results["unfiltered"], unfiltered
    )
    first_delta = calibrations[config.calibration.alphas[0]].delta
    edge = between_region_values(config, env, model, networks, fixed_constraint, first_delta)
    env.close()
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
        "seconds": time.perf_counter() - start,
    }
    with atomic_path(path) as staging:
        staging.write_text(json.dumps(metrics, indent=2))
    record_replays(recorded, config.run_dir / "rollouts.rrd")
    record_inputs(path, inputs, settings)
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
    return path


def report(config: FrankaSweepRecipeConfig) -> Path:
    """Figures, ``report.md`` and ``config.json`` from ``run_dir/metrics.json``."""
    metrics = load_metrics(config.run_dir)
    distances_figure(metrics, config.run_dir / "distances.png")
    between_regions_figure(metrics["between_regions"], config.run_dir / "between_regions.png")
    config_text = json.dumps(asdict(config), indent=2, default=str)
    (config.run_dir / "config.json").write_text(config_text)
    path = config.run_dir / "report.md"
    write_report(metrics, config_text, path)
    print(f"[report] wrote {path}")
    return path


STAGES: dict[str, Callable[[FrankaSweepRecipeConfig], Path]] = {
    "collect": collect,
    "constraints": constraints,
    "world_model": world_model,
    "projector": projector,
    "calibrate": calibrate,
    "filter": train_filters,
    "evaluate": evaluate,
    "report": report,
}


# What each cached artefact records it is made from (its settings; input files aside).
STAGE_SETTINGS: dict[str, Callable[[FrankaSweepRecipeConfig], Any]] = {
    "collect": dataset_expectations,
    "constraints": constraint_expectations,
    "world_model": world_model_settings,
    "projector": projector_settings,
    "calibrate": calibrate_settings,
    "filter": filter_settings,
    "evaluate": evaluate_settings,
}


def run(config: FrankaSweepRecipeConfig) -> dict[str, Path]:
    """Run the selected stages in pipeline order; returns each stage's artefact path."""
    return run_stages(STAGES, config)
