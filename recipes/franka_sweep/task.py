"""The Franka sweep as a `Task`: data, scenes, labels, filters."""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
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
from anysafe_trl.pipeline import (
    CalibrationFile,
    ProjectorJob,
    RunArtefacts,
    StageRecord,
    StageSettings,
    StageSpec,
    Task,
    encode_rows,
    imagination_env,
)
from anysafe_trl.pipeline.runs import collect_dataset
from anysafe_trl.tasks.franka_sweep import (
    TableRegion,
    collect_franka_sweep_dataset,
    render_constraint_scenes,
)
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig
from recipes.franka_sweep.config import FIXED_REGIONS, FrankaSweepRecipeConfig
from recipes.franka_sweep.evaluate import evaluate_filters
from recipes.franka_sweep.filters import (
    SweepFilter,
    calibration_name,
    constraint_rows,
    sweep_filters,
)
from recipes.franka_sweep.report import between_regions_figure, distances_figure, report_lines
from recipes.franka_sweep.sweeps import calibration_scores as sweep_calibration_scores


@dataclass(frozen=True)
class SweepFilterInputs:
    """What the Franka filters' envs share, computed once.

    Args:
        bank: ``[N, latent]`` constraint latents: training images, then the train split's
            constraint scenes.
        classifier_rows: training latents with their ``"object_positions"``, for the fixed
            filters' region classifiers (``None`` without fixed filters).

    Examples:
        >>> SweepFilterInputs(torch.zeros(3, 8)).bank.shape
        torch.Size([3, 8])
    """

    bank: torch.Tensor
    classifier_rows: TensorDict | None = None


# The dataset entries a world model's auxiliary head may predict: their size, per object
# (``True``) or in all.
AUXILIARY_SIZES = {"object_pixels": (2, True), "object_positions": (2, True), "proprio": (3, False)}


class FrankaSweepTask(Task[FrankaSweepRecipeConfig, SweepFilterInputs, SweepFilter]):
    """The Franka sweep: object occupancy labels the projector, runtime sweeps calibrate.

    Examples:
        >>> from recipes.franka_sweep.config import PRESETS
        >>> FrankaSweepTask().settings(PRESETS["smoke"][1]).world_model.auxiliary_dim
        6
    """

    def settings(self, config: FrankaSweepRecipeConfig) -> StageSettings:
        """What each of the Franka artefacts is made from, by stage (as JSON reads it)."""
        collect = config.collect
        dataset = {
            "config": asdict(config.env),
            "episodes_per_split": collect.episodes(),
            "steps": collect.steps,
            "scripted_fraction": collect.scripted_fraction,
            "seed": collect.seed,
            "seeding": None if collect.seeding == "stream" else collect.seeding,
        }
        return StageSettings(
            dataset=json.loads(json.dumps(dataset)),
            world_model=world_model_sizes(config),
            projector={
                "projector": asdict(config.projector),
                "labels": asdict(config.labels),
                "scene_share": config.constraints.projector_share,
            },
            calibrate={
                **asdict(config.calibration),
                # the calibration sweeps are planned as the evaluation's are
                "sweeps_like": {
                    name: getattr(config.evaluation, name)
                    for name in ("steps", "region_size", "clearance")
                },
            },
            filter=asdict(config.filter),
            evaluate=asdict(config.evaluation),
        )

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

    def projector_job(self, config: FrankaSweepRecipeConfig, run: RunArtefacts) -> ProjectorJob:
        """The train split's latents and its constraint scenes.

        The scenes are ``constraints.projector_share`` of the draws, so that the pairs the
        filter meets at runtime (a scene against an image of objects packed into a region) are
        among those the projector is fitted on.
        """
        share = config.constraints.projector_share
        train_rows, test_rows = latent_rows(config, run, "train", "test")
        scenes = scene_rows(config, run, "train").exclude("region")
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
            CalibrationFile(calibration_name(alpha), alpha, settings.eps)
            for alpha in settings.alphas
        ]

    def calibration_scores(
        self, config: FrankaSweepRecipeConfig, run: RunArtefacts
    ) -> dict[float, torch.Tensor]:
        """One runtime failure state per calibration sweep (`calibration_scores`)."""
        scores = sweep_calibration_scores(config, run.world_model, run.margin)
        return {config.calibration.eps: scores}

    def filter_variants(self, config: FrankaSweepRecipeConfig) -> list[SweepFilter]:
        """AnySafe, then the fixed filters if configured."""
        return sweep_filters(config)

    def filter_inputs(
        self, config: FrankaSweepRecipeConfig, run: RunArtefacts, variants: list[SweepFilter]
    ) -> SweepFilterInputs:
        """The constraint bank, and the fixed filters' classifier rows.

        The bank holds training images and the train split's constraint scenes; the fixed
        filters' classifiers learn from the training latents.
        """
        model, train = run.world_model, run.dataset["train"]
        bank = torch.cat(
            (
                encode_rows(model, train[constraint_rows(config, run.dataset)])["latent"],
                scene_rows(config, run, "train")["latent"],
            )
        )
        if not any(variant.region is not None for variant in variants):
            return SweepFilterInputs(bank)
        rows = labelled_latents(model, train, label_key="object_positions")
        return SweepFilterInputs(bank, rows)

    def filter_env(
        self,
        config: FrankaSweepRecipeConfig,
        variant: SweepFilter,
        inputs: SweepFilterInputs,
        run: RunArtefacts,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """Imagination under AnySafe's margin, or under a fixed filter's region classifier."""
        if start_latents is None:
            raise ValueError(f"Franka filter {variant.name!r} trains in imagination.")
        margin: nn.Module = run.margin
        constraints = inputs.bank
        if variant.region is not None:
            if inputs.classifier_rows is None:
                raise ValueError(f"Filter {variant.name!r} needs the classifier rows.")
            region = FIXED_REGIONS[variant.region]
            margin = region_classifier(config, inputs.classifier_rows, region)
            # One constant constraint: the classifier ignores it, the networks always see it.
            constraints = inputs.bank[:1]
        seed = config.filter.training.seed
        relabel = ConstraintRelabel(constraints, margin, seed=seed)
        return imagination_env(run.world_model, start_latents, relabel, config.filter, sample=False)

    def evaluate(self, config: FrankaSweepRecipeConfig, run: RunArtefacts) -> dict:
        """Replayed sweeps, selectivity, the edge sweep and the diagnosis."""
        return evaluate_filters(config, run)

    def report(
        self, config: FrankaSweepRecipeConfig, metrics: dict, run: RunArtefacts
    ) -> list[str]:
        """The distance and edge-sweep figures, and the report's tables."""
        distances_figure(metrics["test"], run.output("distances.png"))
        between_regions_figure(metrics["between_regions"], run.output("between_regions.png"))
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


def world_model_sizes(config: FrankaSweepRecipeConfig) -> RSSMConfig:
    """The RSSM sizes with the env's image, proprioception, action and auxiliary sizes.

    The auxiliary head predicts ``world_model.training.auxiliary_key`` (the presets: the
    objects' pixel centroids), of the size `AUXILIARY_SIZES` gives; 0 without a target.

    Raises:
        ValueError: the key is not one of `AUXILIARY_SIZES`.
    """
    key = config.world_model.training.auxiliary_key
    auxiliary = 0
    if key is not None:
        if key not in AUXILIARY_SIZES:
            raise ValueError(
                f"world_model.training.auxiliary_key {key!r} is not a dataset entry the "
                f"Franka world model can predict; use one of {sorted(AUXILIARY_SIZES)} or None."
            )
        size, per_object = AUXILIARY_SIZES[key]
        auxiliary = size * config.env.num_objects if per_object else size
    return dataclasses.replace(
        config.world_model.model,
        image_size=config.env.image_size,
        proprio_dim=3,
        action_dim=3,
        auxiliary_dim=auxiliary,
    )


def constraints(config: FrankaSweepRecipeConfig, run: RunArtefacts, record: StageRecord) -> Path:
    """Render the constraint scenes into the run's ``constraint_scenes``, or check them."""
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

    (path,) = record.artefacts
    return collect_dataset(path, write, constraint_expectations(config), redo=config.redo)


def load_constraint_scenes(config: FrankaSweepRecipeConfig, run: RunArtefacts) -> OfflineDataset:
    """The rendered constraint scenes of `constraints`."""
    return OfflineDataset.load(run.own("constraint_scenes"), expect=constraint_expectations(config))


def label_similarity(config: FrankaSweepRecipeConfig) -> Callable:
    """The projector's label: object-occupancy similarity of normalised pixel centroids."""
    return functools.partial(object_occupancy_similarity, bandwidth=config.labels.bandwidth)


def latent_rows(
    config: FrankaSweepRecipeConfig, run: RunArtefacts, *splits: str
) -> list[TensorDict]:
    """Posterior and single-image latents of each split, with ``"label"`` = normalised centroids.

    ``"label"`` holds each object's pixel centroid divided by the image size, flattened to
    ``[2 N]``: what the label and the positive-pair rule read.
    """
    rows = []
    for split in splits:
        latents = run.labelled(split, label_key="object_pixels")
        latents["label"] = latents.pop("object_pixels").flatten(-2) / config.env.image_size
        rows.append(latents)
    return rows


def scene_rows(config: FrankaSweepRecipeConfig, run: RunArtefacts, split: str) -> TensorDict:
    """Single-image latents of the constraint scenes of ``split``, with their regions.

    Labelled like `latent_rows` (``"label"``: the packed objects' normalised pixel
    centroids); ``"region"`` holds each scene's region.
    """
    scenes = load_constraint_scenes(config, run)[split]
    rows = encode_rows(run.world_model, scenes).select("latent")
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


def own_stages() -> list[StageSpec[FrankaSweepRecipeConfig]]:
    """The Franka recipe's own stage: the constraint scenes, which every later stage reads."""
    return [
        StageSpec(
            "constraints",
            constraints,
            "constraint_scenes/",
            read_by=("projector", "calibrate", "filter", "evaluate"),
            artefacts=lambda config, run: (run.own("constraint_scenes"),),
            settings=constraint_expectations,
        )
    ]


TASK = FrankaSweepTask()
