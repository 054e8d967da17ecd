"""Stages of the Dubins recipe; each caches its artefact in the run folder."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm.auto import tqdm

from anysafe_trl._io import atomic_path
from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.data import OfflineDataset
from anysafe_trl.evaluation import rescue_rate
from anysafe_trl.modules import (
    CosineMargin,
    labelled_latents,
    load_failure_classifier,
    load_projector,
    pair_correlation,
    train_failure_classifier,
    train_projector,
)
from anysafe_trl.objectives import load_safety_networks, train_reach_avoid
from anysafe_trl.recording import RerunLogger
from anysafe_trl.tasks.dubins import (
    ConstantTurnPolicy,
    DubinsAvoidSet,
    EulerAvoidSet,
    collect_dubins_dataset,
    dubins_position_similarity,
    dubins_positions_within,
    plot_heading_slices,
    render_dubins,
)
from anysafe_trl.world_models import (
    RSSMConfig,
    RSSMWorldModel,
    load_world_model,
    train_world_model,
)
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.evaluate import (
    EvaluationContext,
    calibration_name,
    closed_loop,
    evaluation_grid,
    example_rollouts,
    failure_set_recall,
    grid_confusion,
    pick_constraints,
    thresholds,
)
from recipes.dubins.filters import (
    FIXED_CENTRE,
    PRIVILEGED,
    TABLE_I,
    TABLE_II,
    UNCALIBRATED,
    VariantParts,
    training_env,
    variant_parts,
)
from recipes.dubins.report import (
    calibrated_sets_figure,
    record_rollouts,
    trajectories_figure,
    write_report,
)
from recipes.provenance import is_current, record_inputs
from recipes.stages import (
    collect_dataset,
    discard_stale,
    encode_rows,
    filters_to_train,
    load_metrics,
    reuse_artefact,
    run_stages,
    training_device,
)

# The projector's label: the true position, compared by Dubins' position similarity.
LABELS = {"similarity": dubins_position_similarity, "label_key": "state"}


def dataset_expectations(config: DubinsRecipeConfig) -> dict:
    """The metadata a cached dataset must have to serve this configuration."""
    return {
        "env_params": asdict(config.env),
        "episodes_per_split": config.collect.episodes(),
        "seed": config.collect.seed,
        "num_envs": config.collect.num_envs,
    }


def collect(config: DubinsRecipeConfig) -> Path:
    """Collect the world-model dataset into ``run_dir/dataset``, or check the cached one."""

    def write(target: Path) -> OfflineDataset:
        return collect_dubins_dataset(
            target,
            config.collect.episodes(),
            config.env,
            seed=config.collect.seed,
            num_envs=config.collect.num_envs,
            progress=config.progress,
        )

    path = config.run_dir / "dataset"
    return collect_dataset(path, write, dataset_expectations(config), redo=config.redo)


def truth_radii(config: DubinsRecipeConfig) -> list[float]:
    """Failure radii with a ground truth: the main one and each calibration radius."""
    return sorted({config.ground_truth.eps, *config.calibration.eps_values})


def load_truth(config: DubinsRecipeConfig, eps: float) -> EulerAvoidSet:
    """The ground truth of radius ``eps`` for the env's own Euler dynamics."""
    env = config.env
    return EulerAvoidSet(eps, speed=env.speed, dt=env.dt, max_turn_rate=env.max_turn_rate)


def ground_truth_settings(config: DubinsRecipeConfig) -> dict[float, dict]:
    """The continuous-time avoid problems by radius: what each cached solve is keyed on."""
    problem = {
        "speed": config.env.speed,
        "max_turn_rate": config.env.max_turn_rate,
        "grid": config.ground_truth.grid,
    }
    return {eps: problem for eps in truth_radii(config)}


def continuous_truth(config: DubinsRecipeConfig, eps: float) -> DubinsAvoidSet:
    """The cached continuous-time avoid set of radius ``eps`` (solved if missing)."""
    problem = ground_truth_settings(config)[eps]
    return DubinsAvoidSet.cached(
        config.run_dir / "ground_truth", eps, **problem, progress=config.progress
    )


def ground_truth(config: DubinsRecipeConfig) -> Path:
    """Solve the continuous-time avoid sets into ``run_dir/ground_truth``, or reuse them.

    The evaluation labels with :class:`~anysafe_trl.tasks.dubins.EulerAvoidSet`, the env's own
    dynamics; the continuous-time solve is its cross-check, and the share of evaluation-grid
    states the two label differently is printed.
    """
    folder = config.run_dir / "ground_truth"
    if config.redo and folder.exists():
        shutil.rmtree(folder)
    grid, centre = evaluation_grid(config).reshape(-1, 3), torch.zeros(2)
    for eps in truth_radii(config):
        solved = continuous_truth(config, eps)
        info = solved.info
        differ = solved.is_safe(grid, centre) != load_truth(config, eps).is_safe(grid, centre)
        print(
            f"[ground_truth] eps {eps}: {info['iterations']} iterations, "
            f"last change {info['last_change']:.1e}, solved in {info['seconds']:.1f} s; "
            f"Euler and continuous-time labels differ on {differ.float().mean().item():.2%} "
            "of the evaluation grid (disk at its centre)"
        )
    return folder


def world_model_config(config: DubinsRecipeConfig) -> RSSMConfig:
    """The world model's sizes, at the env's image size."""
    return dataclasses.replace(config.world_model.model, image_size=config.env.image_size)


def world_model_settings(config: DubinsRecipeConfig) -> dict:
    """What the world model is made from, beside the dataset."""
    return {
        "model": asdict(world_model_config(config)),
        "training": asdict(config.world_model.training),
    }


def world_model(config: DubinsRecipeConfig) -> Path:
    """Train the world model into ``run_dir/world_model.pt``, resuming a partial run."""
    path = config.run_dir / "world_model.pt"
    inputs = [config.run_dir / "dataset"]
    discard_stale("world_model", path, inputs, world_model_settings(config), redo=config.redo)
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    start = time.perf_counter()
    train_world_model(
        dataset,
        world_model_config(config),
        config.world_model.training,
        path,
        logger=RerunLogger("world_model", config.run_dir, application_id="anysafe_trl_world_model"),
        device=training_device(config.device),
        progress=config.progress,
    )
    print(f"[world_model] {path} ready after {time.perf_counter() - start:.1f} s")
    return path


def _latent_rows(config: DubinsRecipeConfig, *splits: str) -> list:
    """Posterior and single-image latents of each split's rows, with the privileged state."""
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    return [labelled_latents(model, dataset[split], label_key="state") for split in splits]


def projector_settings(config: DubinsRecipeConfig) -> dict:
    """What the projector is made from, beside the world model and the dataset."""
    return asdict(config.projector)


def projector(config: DubinsRecipeConfig) -> Path:
    """Train the failure projector into ``run_dir/projector.pt`` on train-split latents."""
    path = config.run_dir / "projector.pt"
    inputs = [config.run_dir / "world_model.pt", config.run_dir / "dataset"]
    if reuse_artefact("projector", path, inputs, projector_settings(config), redo=config.redo):
        return path
    path.unlink(missing_ok=True)
    train_rows, test_rows = _latent_rows(config, "train", "test")
    trained = train_projector(
        train_rows, config.projector, path, **LABELS, progress=config.progress
    )
    record_inputs(path, inputs, projector_settings(config))
    single = test_rows["single_image"]
    print(
        f"[projector] wrote {path}: correlation with the label on test pairs "
        f"{pair_correlation(trained, test_rows[~single], **LABELS):.3f} (posterior latents), "
        f"{pair_correlation(trained, test_rows[single], **LABELS):.3f} (single images)"
    )
    return path


def calibrate_settings(config: DubinsRecipeConfig) -> dict:
    """What the thresholds are made from, beside the projector and the world model.

    The constraint box picks which images may be a pair's constraint; the ground truth's eps
    picks which radius is the main threshold, ``calibration.pt``.
    """
    return {
        **asdict(config.calibration),
        "constraint_box": config.filter.constraint_half_width,
        "main_eps": config.ground_truth.eps,
    }


def calibrate(config: DubinsRecipeConfig) -> Path:
    """Calibrate ``delta`` on similar calibration-split pairs, one file per radius."""
    path = config.run_dir / "calibration.pt"
    paths = {
        eps: config.run_dir / calibration_name(config, eps) for eps in config.calibration.eps_values
    }
    inputs = [config.run_dir / "projector.pt", config.run_dir / "world_model.pt"]
    settings = calibrate_settings(config)
    complete = all(target.exists() for target in paths.values())
    if complete and reuse_artefact("calibrate", path, inputs, settings, redo=config.redo):
        return path
    projector_path = config.run_dir / "projector.pt"
    margin = CosineMargin(load_projector(projector_path))
    [calibration_rows] = _latent_rows(config, "calibration")
    positions = calibration_rows["state"][:, :2]
    # Constraints are images of the kind shown at evaluation: a car in the constraint box.
    shown = (positions.abs() <= config.filter.constraint_half_width).all(-1)
    for eps, target in paths.items():
        scores = similar_pair_scores(
            calibration_rows,
            margin,
            eps=eps,
            num_pairs=config.calibration.pairs,
            similar=dubins_positions_within(eps),
            label_key="state",
            group_key="episode",
            constraint_mask=shown,
        )
        result = CalibrationResult.fit(
            scores,
            alpha=config.calibration.alpha,
            eps=eps,
            split="calibration",
            projector=str(projector_path),
        )
        result.save(target)
        print(
            f"[calibrate] wrote {target}: delta {result.delta:.4f} (alpha {result.alpha}, "
            f"eps {eps}, {result.num_scores} disjoint pairs, one image per episode)"
        )
    record_inputs(path, inputs, settings)
    return path


@torch.no_grad()
def encode_states(model: RSSMWorldModel, states: torch.Tensor, config: DubinsRecipeConfig):
    """Single-image latents of Dubins states ``[N, 3]``, rendered as the env renders them."""
    from tensordict import TensorDict

    pieces = []
    for chunk in states.split(2048):
        observation = TensorDict(
            pixels=render_dubins(chunk, config.env.image_size, config.env.half_width),
            proprio=torch.stack((chunk[:, 2].cos(), chunk[:, 2].sin()), -1),
            batch_size=[len(chunk)],
        )
        pieces.append(model.encode_single(observation)["latent"])
    return torch.cat(pieces)


def filter_parts(config: DubinsRecipeConfig, model: RSSMWorldModel, dataset) -> dict:
    """Constraint bank and fixed constraint shared by every variant (seeded, reproducible)."""
    settings = config.filter
    generator = torch.Generator().manual_seed(config.filter.training.seed)
    train = dataset["train"]
    positions = train["state"][:, :2]
    inside = (positions.abs() <= settings.constraint_half_width).all(-1).nonzero().squeeze(-1)
    chosen = inside[torch.randperm(len(inside), generator=generator)[: settings.constraint_bank]]
    chosen = chosen.sort().values
    fixed_state = torch.tensor([[*FIXED_CENTRE, 0.0]])
    return {
        "constraint_latents": encode_rows(model, train[chosen])["latent"],
        "constraint_centres": positions[chosen],
        "fixed_latent": encode_states(model, fixed_state, config)[0],
    }


def classifier_settings(config: DubinsRecipeConfig) -> float:
    """What Latent-Fix's classifier is made from, beside the world model and the dataset."""
    return config.ground_truth.eps


def fixed_classifier(config: DubinsRecipeConfig, model: RSSMWorldModel, dataset) -> nn.Module:
    """Latent-Fix's failure classifier for the fixed centre disk, trained once and cached."""
    path = config.run_dir / "filters" / "latent_fix_classifier.pt"
    inputs = [config.run_dir / "world_model.pt", config.run_dir / "dataset"]
    if is_current(path, inputs, classifier_settings(config)):
        return load_failure_classifier(path)
    path.unlink(missing_ok=True)
    rows = labelled_latents(model, dataset["train"], label_key="state")
    centre = torch.tensor(FIXED_CENTRE)
    rows["failure"] = (rows["state"][:, :2] - centre).norm(dim=-1) < config.ground_truth.eps
    classifier = train_failure_classifier(rows, path, progress=config.progress)
    record_inputs(path, inputs, classifier_settings(config))
    return classifier


def filter_path(config: DubinsRecipeConfig, variant: str) -> Path:
    """Checkpoint of one filter variant."""
    return config.run_dir / "filters" / f"{variant}.pt"


def build_variant(config: DubinsRecipeConfig, variant: str, shared: dict) -> VariantParts:
    """The parts of one variant from the run's projector and the shared constraint bank."""
    return variant_parts(
        variant,
        projector=load_projector(config.run_dir / "projector.pt"),
        eps=config.ground_truth.eps,
        seed=config.filter.training.seed,
        **shared,
    )


def filter_settings(config: DubinsRecipeConfig) -> dict:
    """What each filter is made from, beside the world model and the projector.

    The privileged margins and Latent-Fix's classifier are drawn at the ground truth's eps,
    and the privileged variants imagine with the env's dynamics. Which variants are trained
    is left out: each one has its own checkpoint.
    """
    return {
        **asdict(dataclasses.replace(config.filter, variants=())),
        "eps": config.ground_truth.eps,
        "env": asdict(config.env),
    }


def train_filters(config: DubinsRecipeConfig) -> Path:
    """Train each configured filter variant into ``run_dir/filters/<variant>.pt``."""
    folder = config.run_dir / "filters"
    # The threshold is applied after training, so the filters do not depend on calibration.
    inputs = [config.run_dir / "world_model.pt", config.run_dir / "projector.pt"]
    paths = {variant: filter_path(config, variant) for variant in config.filter.selected()}
    todo = filters_to_train(paths, inputs, filter_settings(config), redo=config.redo)
    if not todo:
        return folder
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    shared = filter_parts(config, model, dataset)
    if "latent_fix" in todo:
        shared["classifier"] = fixed_classifier(config, model, dataset)
    starts = None
    if any(variant not in PRIVILEGED for variant in todo):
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
    delta = CalibrationResult.load(config.run_dir / "calibration.pt").delta
    for variant in todo:
        parts = build_variant(config, variant, shared)
        env = training_env(
            parts,
            privileged=variant in PRIVILEGED,
            world_model=model,
            start_latents=starts,
            env_params=config.env,
            num_envs=config.filter.imagined_envs,
            horizon=config.filter.horizon,
            sample=config.filter.sample,
            seed=config.filter.training.seed,
        )
        start = time.perf_counter()
        train_reach_avoid(
            env,
            config.filter.training,
            filter_path(config, variant),
            latent_key=parts.latent_key,
            logger=RerunLogger(variant, folder, application_id="anysafe_trl_reach_avoid"),
            unsafe_threshold=0.0 if variant in UNCALIBRATED else delta,
            metadata={"variant": variant},
            progress=config.progress,
        )
        print(f"[filter] {variant} trained in {time.perf_counter() - start:.1f} s")
    return folder


def evaluation_context(
    config: DubinsRecipeConfig, model: RSSMWorldModel, dataset, fixed_latent: torch.Tensor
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


def evaluate_settings(config: DubinsRecipeConfig) -> dict:
    """What the metrics are made from, beside the thresholds and the filters."""
    return {
        "evaluation": asdict(config.evaluation),
        "variants": config.filter.selected(),
        "ground_truth": {"eps": config.ground_truth.eps, "env": asdict(config.env)},
    }


def evaluate(config: DubinsRecipeConfig) -> Path:
    """Evaluate every trained filter into ``run_dir/metrics.json``, figures and a recording."""
    path = config.run_dir / "metrics.json"
    inputs = [
        *(config.run_dir / calibration_name(config, eps) for eps in config.calibration.eps_values),
        *(filter_path(config, variant) for variant in config.filter.selected()),
    ]
    settings = evaluate_settings(config)
    if reuse_artefact("evaluate", path, inputs, settings, redo=config.redo):
        return path
    start = time.perf_counter()
    torch.manual_seed(config.evaluation.seed)
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    shared = filter_parts(config, model, dataset)
    context = evaluation_context(config, model, dataset, shared["fixed_latent"])
    if "latent_fix" in config.filter.selected():
        shared["classifier"] = fixed_classifier(config, model, dataset)
    eps = config.ground_truth.eps
    metrics: dict = {"variants": {}, "calibration": {}, "figures": []}
    loaded, results = {}, {}
    variants = tqdm(config.filter.selected(), desc="evaluate", disable=not config.progress)
    for variant in variants:
        loaded[variant] = parts, networks = (
            build_variant(config, variant, shared),
            load_safety_networks(filter_path(config, variant)),
        )
        confusion = grid_confusion(variant, parts, networks, context, eps)
        rollouts, results[variant] = closed_loop(config, variant, parts, networks, context, eps)
        metrics["variants"][variant] = {**confusion.summary(), **rollouts}
        print(f"[evaluate] {variant}: {metrics['variants'][variant]}")
    if "anysafe" in loaded:
        parts, networks = loaded["anysafe"]
    else:  # the unfiltered reference only needs the env the AnySafe variant runs on
        parts, networks = build_variant(config, "anysafe", shared), None
    metrics["no_filter"], alone = closed_loop(config, "anysafe", parts, None, context, eps)
    if networks is not None:
        if config.evaluation.hard_facing is not None:
            hard = dataclasses.replace(
                config,
                evaluation=dataclasses.replace(
                    config.evaluation, facing=config.evaluation.hard_facing
                ),
            )
            hard_filtered = closed_loop(hard, "anysafe", parts, networks, context, eps)
            hard_alone = closed_loop(hard, "anysafe", parts, None, context, eps)
            metrics["hard_starts"] = {
                "facing": config.evaluation.hard_facing,
                "anysafe": {
                    **hard_filtered[0],
                    "rescue_rate": rescue_rate(hard_filtered[1], hard_alone[1]),
                },
                "no_filter": hard_alone[0],
            }
        for radius in config.calibration.eps_values:
            if radius == eps:  # the main threshold: measured above
                measured = metrics["variants"]["anysafe"]
            else:
                confusion = grid_confusion("anysafe", parts, networks, context, radius)
                rollouts, _ = closed_loop(config, "anysafe", parts, networks, context, radius)
                measured = {**confusion.summary(), **rollouts}
            metrics["calibration"][str(radius)] = {"delta": context.thresholds[radius], **measured}
        metrics["figures"] = _figures(config, parts, networks, context)
    for radius in config.calibration.eps_values:  # the calibrated set on evaluation pairs
        metrics["calibration"].setdefault(str(radius), {"delta": context.thresholds[radius]})
        metrics["calibration"][str(radius)].update(
            failure_set_recall(parts.margin, context, radius),
            coverage_target=1 - config.calibration.alpha,
        )
    # Measured last, so that the numbers above come out as they always have.
    metrics["references"] = {
        name: closed_loop(config, "anysafe", parts, None, context, eps, task_policy=policy)[0]
        for name, policy in (
            ("straight", ConstantTurnPolicy(0.0)),
            ("hard_left", ConstantTurnPolicy(1.0)),
        )
    }
    for variant, (its_parts, _) in loaded.items():
        own_alone = alone
        if variant != "anysafe":  # a variant with its own constraints has its own reference
            own_alone = closed_loop(config, variant, its_parts, None, context, eps)[1]
        metrics["variants"][variant]["rescue_rate"] = rescue_rate(results[variant], own_alone)
    metrics.update(
        run_dir=str(config.run_dir),
        table_i=list(TABLE_I),
        table_ii=list(TABLE_II),
        seconds=time.perf_counter() - start,
        protocol=(
            f"{len(context.centres)} constraints from held-out test images, "
            f"{config.evaluation.grid_resolution}x{config.evaluation.grid_resolution} xy grid "
            f"of [-{config.evaluation.half_width}, {config.evaluation.half_width}]^2 at "
            f"{config.evaluation.headings} headings (k pi/4), images rendered and encoded; "
            f"{config.evaluation.rollouts} closed-loop rollouts from ground-truth-safe starts "
            "under a pursuit task policy, latents tracked from the real images every step, "
            f"switch margin {config.evaluation.switch_margin}."
        ),
    )
    with atomic_path(path) as staging:
        staging.write_text(json.dumps(metrics, indent=2))
    record_inputs(path, inputs, settings)
    print(f"[evaluate] wrote {path} in {metrics['seconds']:.1f} s")
    return path


def _figures(config, parts, networks, context) -> list[str]:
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
    rollout = example_rollouts(config, "anysafe", parts, networks, context, eps)
    trajectories_figure(rollout, eps, config.run_dir / "trajectories.png")
    record_rollouts(rollout, config.run_dir / "rollouts.rrd")
    return [*names, "calibrated_sets.png", "trajectories.png"]


def report(config: DubinsRecipeConfig) -> Path:
    """Write ``run_dir/report.md`` and ``run_dir/config.json`` from ``metrics.json``."""
    metrics = load_metrics(config.run_dir)
    config_text = json.dumps(asdict(config), indent=2, default=str)
    (config.run_dir / "config.json").write_text(config_text)
    path = config.run_dir / "report.md"
    write_report(metrics, config_text, path)
    print(f"[report] wrote {path}")
    return path


STAGES: dict[str, Callable[[DubinsRecipeConfig], Path]] = {
    "collect": collect,
    "ground_truth": ground_truth,
    "world_model": world_model,
    "projector": projector,
    "calibrate": calibrate,
    "filter": train_filters,
    "evaluate": evaluate,
    "report": report,
}


# What each cached artefact records it is made from (its settings; input files aside).
STAGE_SETTINGS: dict[str, Callable[[DubinsRecipeConfig], Any]] = {
    "collect": dataset_expectations,
    "ground_truth": ground_truth_settings,
    "world_model": world_model_settings,
    "projector": projector_settings,
    "calibrate": calibrate_settings,
    "latent_fix_classifier": classifier_settings,
    "filter": filter_settings,
    "evaluate": evaluate_settings,
}


def run(config: DubinsRecipeConfig) -> dict[str, Path]:
    """Run the selected stages in pipeline order; returns each stage's artefact path."""
    return run_stages(STAGES, config)
