"""Stages of the Franka sweep recipe; each caches its artefact in the run folder."""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from anysafe_trl._io import atomic_path
from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.data import OfflineDataset
from anysafe_trl.data.franka_sweep import collect_franka_sweep_dataset
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import (
    CosineMargin,
    LeastRestrictiveFilter,
    labelled_latents,
    latent_safety_filter,
    load_projector,
    nearest_object_distance,
    object_occupancy_similarity,
    pair_correlation,
    train_failure_classifier,
    train_projector,
)
from anysafe_trl.objectives import load_safety_networks, train_reach_avoid
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import load_world_model, train_world_model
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
    encode_rows,
    filters_to_train,
    reuse_artefact,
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


def world_model_config(config: FrankaSweepRecipeConfig, dataset: OfflineDataset):
    """The RSSM sizes with the env's image, proprioception and action sizes.

    With an auxiliary target (the objects' pixel centroids in the presets), the model gets a
    head of the size of one row of that dataset entry.
    """
    key = config.world_model.training.auxiliary_key
    auxiliary_dim = dataset["train"][key][0].numel() if key is not None else 0
    return dataclasses.replace(
        config.world_model.model,
        image_size=config.env.image_size,
        proprio_dim=3,
        action_dim=3,
        auxiliary_dim=auxiliary_dim,
    )


def world_model(config: FrankaSweepRecipeConfig) -> Path:
    """Train the world model into ``run_dir/world_model.pt``, resuming a partial run."""
    path = config.run_dir / "world_model.pt"
    if config.redo:
        path.unlink(missing_ok=True)
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    start = time.perf_counter()
    train_world_model(
        dataset,
        world_model_config(config, dataset),
        config.world_model.training,
        path,
        recording=config.run_dir / "world_model.rrd",
        device=training_device(config.device),
        progress=config.progress,
    )
    print(f"[world_model] {path} ready after {time.perf_counter() - start:.1f} s")
    return path


def label_similarity(config: FrankaSweepRecipeConfig) -> Callable:
    """The projector's label: object-occupancy similarity of normalised pixel centroids."""
    return functools.partial(object_occupancy_similarity, bandwidth=config.labels.bandwidth)


def latent_rows(config: FrankaSweepRecipeConfig, *splits: str) -> list[TensorDict]:
    """Posterior and single-image latents of each split, with ``"state"`` = normalised centroids.

    ``"state"`` holds each object's pixel centroid divided by the image size, flattened to
    ``[2 N]``: what the label and the positive-pair rule read.
    """
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    rows = []
    for split in splits:
        latents = labelled_latents(model, dataset[split], label_key="object_pixels")
        latents["state"] = latents.pop("object_pixels").flatten(-2) / config.env.image_size
        rows.append(latents)
    return rows


def projector(config: FrankaSweepRecipeConfig) -> Path:
    """Train the failure projector into ``run_dir/projector.pt`` on train-split latents."""
    path = config.run_dir / "projector.pt"
    inputs = [config.run_dir / "world_model.pt", config.run_dir / "dataset"]
    settings = {"projector": asdict(config.projector), "labels": asdict(config.labels)}
    if reuse_artefact("projector", path, inputs, settings, redo=config.redo):
        return path
    path.unlink(missing_ok=True)
    train_rows, test_rows = latent_rows(config, "train", "test")
    similarity = label_similarity(config)
    trained = train_projector(
        train_rows, config.projector, path, similarity=similarity, progress=config.progress
    )
    record_inputs(path, inputs, settings)
    single = test_rows["single_image"]
    correlations = [
        pair_correlation(trained, test_rows[kind], similarity=similarity)
        for kind in (~single, single)
    ]
    print(
        f"[projector] wrote {path}: correlation with the label on test pairs "
        f"{correlations[0]:.3f} (posterior latents), {correlations[1]:.3f} (single images)"
    )
    return path


def calibration_path(config: FrankaSweepRecipeConfig, alpha: float) -> Path:
    """File of the threshold calibrated at ``alpha``."""
    return config.run_dir / f"calibration-alpha{alpha}.pt"


def calibrate(config: FrankaSweepRecipeConfig) -> Path:
    """Calibrate one ``delta`` per ``alpha`` on similar pairs of the calibration split."""
    settings = config.calibration
    paths = [calibration_path(config, alpha) for alpha in settings.alphas]
    inputs = [config.run_dir / "projector.pt", config.run_dir / "world_model.pt"]
    if all(
        reuse_artefact("calibrate", path, inputs, asdict(settings), redo=config.redo)
        for path in paths
    ):
        return paths[0]
    projector_path = config.run_dir / "projector.pt"
    margin = CosineMargin(load_projector(projector_path))
    [rows] = latent_rows(config, "calibration")

    def similar(state: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        return nearest_object_distance(state, other) < settings.eps

    scores = similar_pair_scores(
        rows, margin, eps=settings.eps, num_pairs=settings.pairs, similar=similar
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
        record_inputs(path, inputs, asdict(settings))
        print(
            f"[calibrate] wrote {path}: delta {result.delta:.4f} (alpha {alpha}, eps {result.eps})"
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


def train_filters(config: FrankaSweepRecipeConfig) -> Path:
    """Train AnySafe (and the fixed filters) in imagination into ``run_dir/filters``."""
    folder = config.run_dir / "filters"
    inputs = [config.run_dir / "world_model.pt", config.run_dir / "projector.pt"]
    settings = asdict(config.filter)
    paths = {name: filter_path(config, name) for name in filter_names(config)}
    todo = filters_to_train(paths, inputs, settings, redo=config.redo)
    if not todo:
        return folder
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
    bank = encode_rows(model, train[constraint_rows(config, dataset)])["latent"]
    delta = CalibrationResult.load(calibration_path(config, config.calibration.alphas[0])).delta
    classifier_rows = None
    for name in todo:
        if name == "anysafe":
            margin, constraints, threshold = CosineMargin(load_projector(inputs[1])), bank, delta
        else:
            region = FIXED_REGIONS[int(name.removeprefix("fixed"))]
            if classifier_rows is None:
                classifier_rows = labelled_latents(model, train, label_key="object_positions")
            margin = region_classifier(config, classifier_rows, region)
            # One constant constraint: the classifier ignores it, the networks always see it.
            constraints, threshold = bank[:1], 0.0
        env = TransformedEnv(
            LatentImaginationEnv(
                model,
                starts,
                num_envs=config.filter.imagined_envs,
                max_steps=config.filter.horizon,
                sample=False,
                seed=config.filter.training.seed,
            ),
            ConstraintRelabel(constraints, margin, seed=config.filter.training.seed),
        )
        start = time.perf_counter()
        record_inputs(filter_path(config, name), inputs, settings)
        train_reach_avoid(
            env,
            config.filter.training,
            filter_path(config, name),
            recording=folder / f"{name}.rrd",
            unsafe_threshold=threshold,
            metadata={"filter": name},
            progress=config.progress,
        )
        print(f"[filter] {name} trained in {time.perf_counter() - start:.1f} s")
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


def evaluate(config: FrankaSweepRecipeConfig) -> Path:
    """Replay the evaluation sweeps through every filter into ``run_dir/metrics.json``."""
    path = config.run_dir / "metrics.json"
    names = filter_names(config)
    inputs = [
        *(calibration_path(config, alpha) for alpha in config.calibration.alphas),
        *(filter_path(config, name) for name in names),
    ]
    settings = asdict(config.evaluation)
    if reuse_artefact("evaluate", path, inputs, settings, redo=config.redo):
        return path
    start = time.perf_counter()
    model = load_world_model(config.run_dir / "world_model.pt")
    sweeps, draws = plan_sweeps(config)
    env = sweep_env(config, model)
    networks = {name: load_safety_networks(filter_path(config, name)) for name in names}
    calibrations = {
        alpha: CalibrationResult.load(calibration_path(config, alpha))
        for alpha in config.calibration.alphas
    }
    results: dict[str, list] = {"unfiltered": []}
    recorded = []
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    first = constraint_rows(config, dataset)[:1]
    fixed_constraint = encode_rows(model, dataset["train"][first])["latent"][0]
    steps, margin = config.evaluation.steps, config.evaluation.switch_margin
    for sweep in tqdm(sweeps, desc="replayed sweeps", disable=not config.progress):
        task = ReplayActions(torch.from_numpy(sweep.actions).float())
        results["unfiltered"].append(replay(env, sweep, task, steps)[0])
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
    first_delta = calibrations[config.calibration.alphas[0]].delta
    edge = between_region_values(config, env, model, networks, fixed_constraint, first_delta)
    env.close()
    metrics = {
        "sweeps": len(sweeps),
        "draws": draws,
        "deltas": {str(alpha): calibration.delta for alpha, calibration in calibrations.items()},
        "filters": {name: summarise(replays) for name, replays in results.items()},
        "between_regions": edge,
        "seconds": time.perf_counter() - start,
    }
    with atomic_path(path) as staging:
        staging.write_text(json.dumps(metrics, indent=2))
    record_replays(recorded, config.run_dir / "rollouts.rrd")
    record_inputs(path, inputs, settings)
    for name, summary in metrics["filters"].items():
        print(
            f"[evaluate] {name}: success {summary['success_rate']:.3f}, mean min distance "
            f"{summary['mean_min_distance']:.3f} m, "
            f"interventions {summary['intervention_rate']:.3f}"
        )
    return path


def report(config: FrankaSweepRecipeConfig) -> Path:
    """Figures, ``report.md`` and ``config.json`` from ``run_dir/metrics.json``."""
    metrics = json.loads((config.run_dir / "metrics.json").read_text())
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
    "world_model": world_model,
    "projector": projector,
    "calibrate": calibrate,
    "filter": train_filters,
    "evaluate": evaluate,
    "report": report,
}


def run(config: FrankaSweepRecipeConfig) -> dict[str, Path]:
    """Run the selected stages in pipeline order; returns each stage's artefact path."""
    return run_stages(STAGES, config)
