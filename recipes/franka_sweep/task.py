"""The Franka sweep as a `Task`: data, scenes, labels, filters."""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import EnvBase

from anysafe_trl.data import OfflineDataset, write_offline_dataset
from anysafe_trl.modules import (
    labelled_latents,
    object_occupancy_similarity,
    train_failure_classifier,
)
from anysafe_trl.pipeline.runs import collect_dataset, encode_rows
from anysafe_trl.pipeline.stages import imagination_env, load_dataset, load_run_margin
from anysafe_trl.pipeline.task import CalibrationFile, ProjectorJob
from anysafe_trl.tasks.franka_sweep import (
    TableRegion,
    collect_franka_sweep_dataset,
    render_constraint_scenes,
)
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel, load_world_model
from recipes.franka_sweep.config import FIXED_REGIONS, FrankaSweepRecipeConfig
from recipes.franka_sweep.evaluate import calibration_scores as sweep_calibration_scores
from recipes.franka_sweep.filters import (
    SweepFilter,
    calibration_path,
    constraint_rows,
    sweep_filters,
)
from recipes.franka_sweep.measurements import evaluate_filters
from recipes.franka_sweep.report import between_regions_figure, distances_figure, report_lines


class FrankaSweepTask:
    """The Franka sweep: object occupancy labels the projector, runtime sweeps calibrate.

    Examples:
        >>> FrankaSweepTask().extra_inputs
        ('constraint_scenes',)
    """

    extra_inputs: tuple[str, ...] = ("constraint_scenes",)

    def dataset_expectations(self, config: FrankaSweepRecipeConfig) -> dict:
        """The metadata a cached dataset must have to serve ``config`` (as JSON reads it)."""
        collect = config.collect
        expected = {
            "config": asdict(config.env),
            "episodes_per_split": collect.episodes(),
            "steps": collect.steps,
            "scripted_fraction": collect.scripted_fraction,
            "seed": collect.seed,
            "seeding": None if collect.seeding == "stream" else collect.seeding,
        }
        return json.loads(json.dumps(expected))

    def collect(self, config: FrankaSweepRecipeConfig, target: Path) -> OfflineDataset:
        """Roll out teleoperated and scripted sweeps into ``target``."""
        return collect_franka_sweep_dataset(
            target,
            config.collect.episodes(),
            config.env,
            steps=config.collect.steps,
            scripted_fraction=config.collect.scripted_fraction,
            seed=config.collect.seed,
            seeding=config.collect.seeding,
            workers=config.collect.workers,
            progress=config.progress,
        )

    def world_model_config(
        self, config: FrankaSweepRecipeConfig, dataset: OfflineDataset | None
    ) -> RSSMConfig:
        """The RSSM sizes with the env's image, proprioception and action sizes.

        The auxiliary head's size is one row of its target in ``dataset`` (the presets' target
        is the objects' pixel centroids), or 0 without a target or a dataset.
        """
        key = config.world_model.training.auxiliary_key
        auxiliary = dataset["train"][key][0].numel() if key and dataset is not None else 0
        return dataclasses.replace(
            config.world_model.model,
            image_size=config.env.image_size,
            proprio_dim=3,
            action_dim=3,
            auxiliary_dim=auxiliary,
        )

    def settings(self, config: FrankaSweepRecipeConfig) -> dict:
        """What each of the Franka artefacts is made from, by stage."""
        return {
            "constraints": constraint_expectations(config),
            "projector": {
                "projector": asdict(config.projector),
                "labels": asdict(config.labels),
                "scene_share": config.constraints.projector_share,
            },
            "calibrate": {
                **asdict(config.calibration),
                # the calibration sweeps are planned as the evaluation's are
                "sweeps_like": {
                    name: getattr(config.evaluation, name)
                    for name in ("steps", "region_size", "clearance")
                },
            },
            "filter": asdict(config.filter),
            "evaluate": asdict(config.evaluation),
        }

    def projector_job(self, config: FrankaSweepRecipeConfig, model: RSSMWorldModel) -> ProjectorJob:
        """The train split's latents and its constraint scenes.

        The scenes are ``constraints.projector_share`` of the draws, so that the pairs the
        filter meets at runtime (a scene against an image of objects packed into a region) are
        among those the projector is fitted on.
        """
        share = config.constraints.projector_share
        train_rows, test_rows = latent_rows(config, "train", "test", model=model)
        scenes = scene_rows(config, "train", model).exclude("region")
        weights = torch.cat(
            (
                torch.full((len(train_rows),), (1 - share) / len(train_rows)),
                torch.full((len(scenes),), share / len(scenes)),
            )
        )
        return ProjectorJob(
            rows=torch.cat((train_rows.select(*scenes.keys()), scenes)),
            test_rows=test_rows,
            training=config.labels.projector(config.projector, config.env.num_objects),
            similarity=label_similarity(config),
            label_key="label",
            row_weights=weights,
        )

    def calibration_files(self, config: FrankaSweepRecipeConfig) -> list[CalibrationFile]:
        """One threshold per alpha, all at ``calibration.eps``."""
        settings = config.calibration
        return [
            CalibrationFile(calibration_path(config, alpha).name, alpha, settings.eps)
            for alpha in settings.alphas
        ]

    def calibration_scores(
        self, config: FrankaSweepRecipeConfig, margin: nn.Module, model: RSSMWorldModel
    ) -> dict[float, torch.Tensor]:
        """One runtime failure state per calibration sweep (`calibration_scores`)."""
        return {config.calibration.eps: sweep_calibration_scores(config, model, margin)}

    def filter_variants(self, config: FrankaSweepRecipeConfig) -> list[SweepFilter]:
        """AnySafe, then the fixed filters if configured."""
        return sweep_filters(config)

    def filter_inputs(self, config, model, dataset, variants) -> dict:
        """The constraint bank, and the fixed filters' classifier rows.

        The bank holds training images and the train split's constraint scenes; the fixed
        filters' classifiers learn from the training latents.
        """
        train = dataset["train"]
        bank = torch.cat(
            (
                encode_rows(model, train[constraint_rows(config, dataset)])["latent"],
                scene_rows(config, "train", model)["latent"],
            )
        )
        inputs = {"bank": bank}
        if any(variant.region is not None for variant in variants):
            inputs["classifier_rows"] = labelled_latents(model, train, label_key="object_positions")
        return inputs

    def filter_env(
        self,
        config: FrankaSweepRecipeConfig,
        variant: SweepFilter,
        inputs: dict,
        model: RSSMWorldModel,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """Imagination under AnySafe's margin, or under a fixed filter's region classifier."""
        if variant.region is None:
            margin, constraints = load_run_margin(config), inputs["bank"]
        else:
            region = FIXED_REGIONS[variant.region]
            margin = region_classifier(config, inputs["classifier_rows"], region)
            # One constant constraint: the classifier ignores it, the networks always see it.
            constraints = inputs["bank"][:1]
        seed = config.filter.training.seed
        relabel = ConstraintRelabel(constraints, margin, seed=seed)
        return imagination_env(model, start_latents, relabel, config.filter, sample=False)

    def evaluate(self, config: FrankaSweepRecipeConfig) -> dict:
        """Replayed sweeps, selectivity, the edge sweep and the diagnosis."""
        return evaluate_filters(config)

    def report(self, config: FrankaSweepRecipeConfig, metrics: dict) -> list[str]:
        """The distance and edge-sweep figures, and the report's tables."""
        distances_figure(metrics["test"], config.run_dir / "distances.png")
        between_regions_figure(metrics["between_regions"], config.run_dir / "between_regions.png")
        return report_lines(metrics)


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
    """The rendered constraint scenes of `constraints`."""
    return OfflineDataset.load(
        config.run_dir / "constraint_scenes", expect=constraint_expectations(config)
    )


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
    dataset = load_dataset(TASK, config)
    rows = []
    for split in splits:
        latents = labelled_latents(model, dataset[split], label_key="object_pixels")
        latents["label"] = latents.pop("object_pixels").flatten(-2) / config.env.image_size
        rows.append(latents)
    return rows


def scene_rows(config: FrankaSweepRecipeConfig, split: str, model=None) -> TensorDict:
    """Single-image latents of the constraint scenes of ``split``, with their regions.

    Labelled like `latent_rows` (``"label"``: the packed objects' normalised pixel
    centroids); ``"region"`` holds each scene's region.
    """
    model = model if model is not None else load_world_model(config.run_dir / "world_model.pt")
    scenes = load_constraint_scenes(config)[split]
    rows = encode_rows(model, scenes).select("latent")
    rows["label"] = scenes["object_pixels"][:].flatten(-2) / config.env.image_size
    rows["region"] = scenes["region"][:]
    rows["single_image"] = torch.ones(rows.shape[0], dtype=torch.bool)
    return rows


def region_classifier(config: FrankaSweepRecipeConfig, rows: TensorDict, region: TableRegion):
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


TASK = FrankaSweepTask()
