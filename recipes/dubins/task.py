"""The Dubins car as a `Task`: data, labels, filters, evaluation."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from dataclasses import asdict
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from anysafe_trl.calibration import similar_pair_scores
from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import labelled_rows, position_kernel_similarity, row_latents
from anysafe_trl.pipeline import (
    CalibrationFile,
    ProjectorJob,
    RunArtefacts,
    StageRecord,
    StageSettings,
    StageSpec,
    Task,
)
from anysafe_trl.pipeline.cache import StageCache
from anysafe_trl.tasks.dubins import (
    DubinsAvoidSet,
    collect_dubins_dataset,
    dubins_position_similarity,
    dubins_positions_within,
)
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.context import calibration_name, evaluation_grid, load_truth, truth_radii
from recipes.dubins.evaluate import evaluate_filters
from recipes.dubins.filters import (
    CLASSIFIER,
    VARIANTS,
    DubinsFilterInputs,
    DubinsVariant,
    build_variant,
    classifier_artefacts,
    classifier_settings,
    filter_parts,
    latent_fix_classifier,
    training_env,
)
from recipes.dubins.report import report_lines


class DubinsTask(Task[DubinsRecipeConfig, DubinsFilterInputs, DubinsVariant]):
    """The Dubins car: positions label the projector, the pairs within ``eps`` calibrate.

    Examples:
        >>> from recipes.dubins.config import PRESETS
        >>> [variant.name for variant in DubinsTask().filter_variants(PRESETS["smoke"][1])]
        ['anysafe']
    """

    def settings(self, config: DubinsRecipeConfig) -> StageSettings:
        """What each of the Dubins artefacts is made from, by stage.

        The privileged margins are drawn at the ground truth's eps, and the privileged
        variants imagine with the env's dynamics. Which variants are trained is left out of
        the filters' settings: each one has its own checkpoint. The constraint box picks which
        images may be a calibration pair's constraint.
        """
        return StageSettings(
            dataset={
                "env_params": asdict(config.env),
                "episodes_per_split": config.collect.episodes(),
                "seed": config.collect.seed,
                "num_envs": config.collect.num_envs,
            },
            world_model=dataclasses.replace(
                config.world_model.model, image_size=config.env.image_size
            ),
            projector={**asdict(config.projector), "label_bandwidth": config.label_bandwidth},
            calibrate={
                **asdict(config.calibration),
                "constraint_box": config.filter.constraint_half_width,
                "main_eps": config.ground_truth.eps,
            },
            filter={
                **asdict(dataclasses.replace(config.filter, variants=())),
                "eps": config.ground_truth.eps,
                "env": asdict(config.env),
            },
            evaluate={
                "evaluation": asdict(config.evaluation),
                "variants": config.filter.selected(),
                "ground_truth": {"eps": config.ground_truth.eps, "env": asdict(config.env)},
            },
        )

    def collect(self, config: DubinsRecipeConfig, target: Path) -> OfflineDataset:
        """Roll out the cars of ``config.collect`` into ``target``."""
        return collect_dubins_dataset(
            target,
            config.collect.episodes(),
            config.env,
            seed=config.collect.seed,
            num_envs=config.collect.num_envs,
            progress=config.progress,
        )

    def projector_job(self, config: DubinsRecipeConfig, run: RunArtefacts) -> ProjectorJob:
        """Train-split latents labelled by the true positions' similarity.

        The paper's ``1 - d / sqrt(2)`` (`dubins_position_similarity`), or with
        ``label_bandwidth`` the Gaussian kernel of the distance
        (`position_kernel_similarity`).
        """
        return ProjectorJob(
            rows=run.labelled("train", label_key="state"),
            test_rows=run.labelled("test", label_key="state"),
            training=config.projector,
            similarity=(
                dubins_position_similarity
                if config.label_bandwidth is None
                else functools.partial(
                    position_kernel_similarity, bandwidth=config.label_bandwidth, dims=2
                )
            ),
            label_key="state",
        )

    def calibration_files(self, config: DubinsRecipeConfig) -> list[CalibrationFile]:
        """One threshold per calibration radius; the main radius's first."""
        radii = sorted(
            config.calibration.eps_values, key=lambda eps: eps != config.ground_truth.eps
        )
        return [
            CalibrationFile(calibration_name(config, eps), config.calibration.alpha, eps)
            for eps in radii
        ]

    def calibration_scores(
        self, config: DubinsRecipeConfig, run: RunArtefacts
    ) -> dict[float, torch.Tensor]:
        """Scores of disjoint similar pairs per radius, one image per episode.

        Constraints are images of the kind shown at evaluation: a car in the constraint box.
        The pairs are drawn on the labels, and only their images are encoded.
        """
        split, margin = run.dataset["calibration"], run.margin
        rows = labelled_rows(split, label_key="state")
        shown = (rows["state"][:, :2].abs() <= config.filter.constraint_half_width).all(-1)
        return {
            eps: similar_pair_scores(
                rows,
                margin,
                eps=eps,
                num_pairs=config.calibration.pairs,
                similar=dubins_positions_within(eps),
                label_key="state",
                group_key="episode",
                constraint_mask=shown,
                encode=functools.partial(row_latents, run.world_model, split),
                seed=config.calibration.seed,
            )
            for eps in config.calibration.eps_values
        }

    def filter_variants(self, config: DubinsRecipeConfig) -> list[DubinsVariant]:
        """The configured variants, in report order."""
        return [VARIANTS[name] for name in config.filter.selected()]

    def filter_inputs(
        self, config: DubinsRecipeConfig, run: RunArtefacts, variants: list[DubinsVariant]
    ) -> DubinsFilterInputs:
        """The constraint bank, the fixed constraint and (for Latent-Fix) its classifier."""
        return filter_parts(config, run, [variant.name for variant in variants])

    def filter_env(
        self,
        config: DubinsRecipeConfig,
        variant: DubinsVariant,
        inputs: DubinsFilterInputs,
        run: RunArtefacts,
        start_latents: TensorDictBase | None,
    ) -> EnvBase:
        """Imagination under the variant's margin, or the true car for a privileged one."""
        return training_env(
            config,
            build_variant(config, variant, inputs, run.projector),
            privileged=variant.privileged,
            world_model=run.world_model,
            start_latents=start_latents,
        )

    def evaluate(self, config: DubinsRecipeConfig, run: RunArtefacts) -> dict:
        """The paper's protocol and the stricter rows (`evaluate_filters`)."""
        return evaluate_filters(config, run)

    def report(self, config: DubinsRecipeConfig, metrics: dict, run: RunArtefacts) -> list[str]:
        """Tables I-III beside the paper, and the protocol's references."""
        return report_lines(metrics)


def ground_truth_settings(config: DubinsRecipeConfig) -> dict[float, dict]:
    """The continuous-time avoid problems by radius: what each cached solve is keyed on."""
    problem = {
        "speed": config.env.speed,
        "max_turn_rate": config.env.max_turn_rate,
        "grid": config.ground_truth.grid,
    }
    return {eps: problem for eps in truth_radii(config)}


def ground_truth(config: DubinsRecipeConfig, run: RunArtefacts, record: StageRecord) -> Path:
    """Solve the continuous-time avoid sets into the run's ``ground_truth``, or reuse them.

    The evaluation labels with `EulerAvoidSet`, the env's own
    dynamics; the continuous-time solve is its cross-check, and the share of evaluation-grid
    states the two label differently is printed.
    """
    (folder,) = record.artefacts
    if config.redo and folder.exists():
        shutil.rmtree(folder)
    grid, centre = evaluation_grid(config).reshape(-1, 3), torch.zeros(2)
    problems = ground_truth_settings(config)
    solves = [
        DubinsAvoidSet.cache_path(folder, eps, **problem) for eps, problem in problems.items()
    ]
    StageCache("ground_truth", record, redo=config.redo).remove_others(
        folder, "dubins_avoid_*.pt", keep=solves
    )
    for eps, problem in problems.items():
        solved = DubinsAvoidSet.cached(folder, eps, **problem, progress=config.progress)
        info = solved.info
        differ = solved.is_safe(grid, centre) != load_truth(config, eps).is_safe(grid, centre)
        print(
            f"[ground_truth] eps {eps}: {info['iterations']} iterations, "
            f"last change {info['last_change']:.1e}, solved in {info['seconds']:.1f} s; "
            f"Euler and continuous-time labels differ on {differ.float().mean().item():.2%} "
            "of the evaluation grid (disk at its centre)"
        )
    return folder


def own_stages() -> list[StageSpec[DubinsRecipeConfig]]:
    """The Dubins recipe's own stages: the ground-truth cross-check and Latent-Fix's classifier.

    The evaluation labels with the Euler truth, which needs no solve, so nothing reads the
    ground truth's artefact. Latent-Fix's filter trains on the classifier too, but the filters
    share one record, so it is not among the filter stage's inputs: a Latent-Fix filter would
    make every filter stale. The classifier is made from the dataset, the world model and the
    ground truth's eps, which the filters' record holds already; it runs before them.
    """
    return [
        StageSpec(
            "ground_truth",
            ground_truth,
            "ground_truth/ (avoid-set solves)",
            settings=ground_truth_settings,
        ),
        StageSpec(
            "latent_fix_classifier",
            latent_fix_classifier,
            CLASSIFIER + " (with Latent-Fix, whose filter reads it)",
            reads=("collect", "world_model"),
            read_by=("evaluate",),
            artefacts=classifier_artefacts,
            settings=classifier_settings,
            recorded=True,
        ),
    ]


TASK = DubinsTask()
