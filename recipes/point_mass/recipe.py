"""The point-mass recipe: its configuration, its task and its grid evaluation."""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal, get_args

import torch
from tensordict import TensorDict

from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.evaluation import SafetyConfusion
from anysafe_trl.modules import ProjectorTrainingConfig, position_kernel_similarity
from anysafe_trl.objectives import ReachAvoidTrainingConfig, load_safety_networks
from anysafe_trl.pipeline.config import FilterStage, RunOptions, WorldModelStage
from anysafe_trl.pipeline.defaults import AnySafeDefaults
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID, encode_rows
from anysafe_trl.pipeline.stages import (
    Recipe,
    filter_path,
    labelled_split,
    load_dataset,
    load_run_margin,
    load_run_world_model,
)
from anysafe_trl.pipeline.task import FilterVariant, ProjectorJob
from anysafe_trl.tasks.point_mass import collect_point_mass_dataset, render_point_mass
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal["collect", "world_model", "projector", "calibrate", "filter", "evaluate", "report"]


@dataclass(frozen=True)
class PointMassRecipeConfig(RunOptions):
    """Avoid the disk of radius ``eps`` around the dot shown in a constraint image.

    Args:
        run_dir: folder holding every stage's artefact.
        episodes: episodes of the train, calibration and test splits.
        steps: steps per episode.
        eps: failure radius. The point mass can always stop, so the safe set is exactly the
            states at least ``eps`` from the constraint's dot.
        label_bandwidth: the projector's label is the Gaussian kernel of the two positions'
            distance with this bandwidth (a kernel, so cosines can fit it).
        alpha: calibration miscoverage.
        pairs: calibration pairs (disjoint, one image per episode).
        grid: side of the evaluation grid of positions, and constraints (test images).
        world_model: the world model (its image size is 32, its action size 2).
        projector: the projector's training.
        filter: the filter stage. Its target reads each state's own margin
            (``next_margin=False``): the point mass moves 0.1 a step, so from within 0.1 of the
            disk's edge it leaves in one step, and a value of the next margins alone calls those
            states safe.
        stages: stages to run, in pipeline order.

    Examples:
        >>> PointMassRecipeConfig(eps=0.2).eps
        0.2
    """

    run_dir: Path = Path("runs/point-mass-quick")
    episodes: tuple[int, int, int] = (400, 400, 40)
    steps: int = 30
    eps: float = 0.3
    label_bandwidth: float = 0.2
    alpha: float = 0.05
    pairs: int = 150
    grid: tuple[int, int] = (21, 20)
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(32, stoch_dim=16, deter_dim=128, hidden_dim=128, channels=16, grayscale=True),
        WorldModelTrainingConfig(steps=1500, slice_len=24),
    )
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(steps=2000, hidden=(128,))
    filter: FilterStage = FilterStage(
        ReachAvoidTrainingConfig(
            updates=8000, hidden=(128, 128), gamma_anneal_updates=4000, next_margin=False
        ),
        horizon=8,
    )
    stages: tuple[Stage, ...] = get_args(Stage)


class PointMassTask(AnySafeDefaults):
    """Positions label the projector; disjoint pairs closer than ``eps`` calibrate.

    Examples:
        >>> task = PointMassTask()
        >>> [file.name for file in task.calibration_files(PRESETS["smoke"][1])]
        ['calibration.pt']
    """

    def dataset_expectations(self, config):
        """The splits and episode length a cached dataset must have."""
        return {"episodes_per_split": self._splits(config), "steps": config.steps}

    def _splits(self, config) -> dict[str, int]:
        return dict(zip(("train", "calibration", "test"), config.episodes, strict=True))

    def collect(self, config, target):
        """Random velocity commands from random starts, rendered."""
        return collect_point_mass_dataset(target, self._splits(config), steps=config.steps)

    def world_model_config(self, config, dataset):
        """32 px images, no proprioception, 2-d actions."""
        return replace(config.world_model.model, image_size=32, proprio_dim=0, action_dim=2)

    def settings(self, config):
        """What the projector, threshold, filter and metrics are made from."""
        calibrate = {"alpha": config.alpha, "eps": config.eps, "pairs": config.pairs}
        evaluate = {"eps": config.eps, "grid": config.grid}
        return {
            "projector": {**asdict(config.projector), "label_bandwidth": config.label_bandwidth},
            "calibrate": calibrate,
            "filter": asdict(config.filter),
            "evaluate": evaluate,
        }

    def projector_job(self, config, model):
        """Train-split latents labelled by the true position."""
        rows, test = (
            labelled_split(self, config, split, label_key="state") for split in ("train", "test")
        )
        similarity = functools.partial(position_kernel_similarity, bandwidth=config.label_bandwidth)
        return ProjectorJob(rows, test, config.projector, similarity, label_key="state")

    def calibration_scores(self, config, margin, model):
        """Scores of disjoint pairs of calibration images closer than ``eps``."""

        def similar(a, b):
            return (a - b).norm(dim=-1) < config.eps

        rows = labelled_split(self, config, "calibration", label_key="state")
        scores = similar_pair_scores(
            rows, margin, eps=config.eps, num_pairs=config.pairs, similar=similar, label_key="state"
        )
        return {config.eps: scores}

    @torch.no_grad()
    def evaluate(self, config):
        """The value against the true safe set on a grid of positions, per test constraint."""
        model, test = load_run_world_model(config), load_dataset(self, config)["test"]
        side, count = config.grid
        axis = torch.linspace(-1, 1, side)
        grid = torch.cartesian_prod(axis, axis)
        latents = model.encode_single(
            TensorDict(pixels=render_point_mass(grid, 32), batch_size=[len(grid)])
        )["latent"]
        chosen = torch.linspace(0, test.shape[0] - 1, count).long()
        constraints = encode_rows(model, test[chosen])["latent"]
        networks = load_safety_networks(filter_path(config, FilterVariant("anysafe")))
        margin = load_run_margin(config)
        delta = CalibrationResult.load(config.run_dir / "calibration.pt").delta
        totals, values = {}, []
        for centre, constraint in zip(test["state"][chosen], constraints, strict=True):
            inputs = TensorDict(latent=latents, constraint=constraint.expand(len(grid), -1))
            truth = (grid - centre).norm(dim=-1) >= config.eps
            values.append(networks.value(inputs).squeeze(-1))
            for name, safe in (
                ("filter", values[-1] > delta),
                ("failure_set", margin(latents, inputs["constraint"]).squeeze(-1) > delta),
                ("always_safe", torch.ones_like(truth)),
            ):
                confusion = SafetyConfusion.from_labels(safe, truth)
                totals[name] = confusion + totals[name] if name in totals else confusion
        summaries = {name: total.summary() for name, total in totals.items()}
        return {"delta": delta, "mean_value": torch.cat(values).mean().item(), **summaries}

    def report(self, config, metrics):
        """The grid confusion of the filter, its failure set and the always-safe guess."""
        lines = ["# Point mass: AnySafe on a grid", "", "| predictor | FPR | recall | B.Acc. |"]
        lines.append("|---|---|---|---|")
        for name in ("filter", "failure_set", "always_safe"):
            row = metrics[name]
            lines.append(
                f"| {name} | {row['fpr']:.3f} | {row['recall']:.3f} | "
                f"{row['balanced_accuracy']:.3f} |"
            )
        return lines


RECIPE = Recipe(PointMassTask())
PRESETS = {
    "smoke": (
        "CI check of every stage in seconds; its numbers mean nothing.",
        PointMassRecipeConfig(
            run_dir=Path("runs/point-mass-smoke"),
            episodes=(16, 40, 4),
            steps=8,
            alpha=0.1,
            pairs=10,
            world_model=WorldModelStage(
                RSSMConfig(32, stoch_dim=8, deter_dim=16, hidden_dim=16, channels=4),
                WorldModelTrainingConfig(steps=4, batch_size=4, slice_len=8),
            ),
            projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
            filter=FilterStage(
                replace(SMOKE_REACH_AVOID, next_margin=False),
                imagined_envs=16,
                horizon=4,
                single_image_starts=32,
                constraint_bank=32,
            ),
            grid=(5, 2),
        ),
    ),
    "quick": ("The default: a full run on a 2-core CPU.", PointMassRecipeConfig()),
}
