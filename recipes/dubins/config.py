"""Configuration and presets of the Dubins recipe."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, cast, get_args

from anysafe_trl._checks import require_counts, require_level, require_positive
from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.pipeline import FilterStage, RunOptions, WorldModelStage
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.tasks.dubins import AvoidGrid, DubinsCarParams
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

# The filters of the report: the method, Table I's baselines and Table II's conditioning
# ablations (recipes/dubins/filters.py builds each).
Variant = Literal[
    "anysafe",
    "latent_fix",
    "no_projector",
    "latent_fix_cont",
    "z_x_prototypes",
    "z_x_projected",
    "projected_x_projected",
    "privileged_any",
    "privileged_fix",
]

TABLE_I: tuple[Variant, ...] = (
    "privileged_fix",
    "privileged_any",
    "latent_fix",
    "latent_fix_cont",
    "no_projector",
    "anysafe",
)
TABLE_II: tuple[Variant, ...] = (
    "anysafe",
    "z_x_prototypes",
    "z_x_projected",
    "projected_x_projected",
)

SPLITS = ("train", "val", "calibration", "test")

# Weight of the actor's squared pre-tanh output in the fallback's loss (see DubinsFilterStage).
SATURATION_PENALTY = 1e-3

Stage = Literal[
    "collect",
    "ground_truth",
    "world_model",
    "latent_fix_classifier",
    "projector",
    "calibrate",
    "filter",
    "evaluate",
    "report",
]


@dataclass(frozen=True)
class CollectConfig:
    """World-model dataset: episodes per split and how they are simulated.

    Args:
        train_episodes: episodes to train the world model on.
        val_episodes: held-out episodes for validation.
        calibration_episodes: held-out episodes whose images calibrate the threshold.
        test_episodes: held-out episodes for final measurements.
        seed: seed of the collection.
        num_envs: cars simulated at once.
    """

    train_episodes: int = 1000
    val_episodes: int = 100
    calibration_episodes: int = 3000
    test_episodes: int = 100
    seed: int = 0
    num_envs: int = 1024

    def __post_init__(self) -> None:
        require_counts(self, *(f"{split}_episodes" for split in SPLITS), "num_envs")

    def episodes(self) -> dict[str, int]:
        """Episodes per split, in the order the splits are collected."""
        return {split: getattr(self, f"{split}_episodes") for split in SPLITS}


@dataclass(frozen=True)
class GroundTruthConfig:
    """Ground-truth avoid set of the failure disks.

    Args:
        eps: radius of the failure disk around a constraint's position.
        grid: grid of the solve (relative positions, padded around the disk).
    """

    eps: float = 0.5
    grid: AvoidGrid = AvoidGrid()

    def __post_init__(self) -> None:
        require_positive(self, "eps")


@dataclass(frozen=True)
class CalibrationConfig:
    """Conformal calibration of the threshold.

    Args:
        alpha: miscoverage level (the paper: 0.005).
        pairs: disjoint similar pairs from the calibration split, one image per episode, each
            pair's constraint an image of the kind the evaluation shows (a car in the filter's
            constraint box); the paper calibrates on 3000 held-out images, ``quick`` holds
            3000 episodes.
        eps_values: radii of the calibration sets (Table III); one threshold each. The ground
            truth's ``eps`` must be among them: it is the filter's main threshold.
        seed: seed of the pairs' draw.
    """

    alpha: float = 0.005
    pairs: int = 750
    eps_values: tuple[float, ...] = (0.3, 0.4, 0.5)
    seed: int = 0

    def __post_init__(self) -> None:
        require_level(self, "alpha", self.alpha)
        require_counts(self, "pairs")
        if not self.eps_values or any(not eps > 0 for eps in self.eps_values):
            raise ValueError(
                f"CalibrationConfig: eps_values must be positive radii, got {self.eps_values}."
            )


@dataclass(frozen=True)
class EvaluationConfig:
    """The paper's evaluation protocol, on two disjoint sets of episodes.

    Everything is measured twice: on ``validation`` episodes (constraints from the dataset's
    ``val`` split, starts drawn with ``validation_seed``), where settings such as the switch
    margin and the fallback are chosen, and on ``test`` episodes (the ``test`` split,
    ``test_seed``), which no choice looks at and which the report's headline tables show.

    Args:
        constraints: constraint images per set (states of the set's dataset split with
            ``|x|, |y| <= 0.5``).
        headings: headings of the grid, ``k pi / 4`` for ``k < headings``.
        half_width: the grid covers ``[-half_width, half_width]^2``.
        grid_resolution: grid nodes per axis.
        rollouts: closed-loop rollouts from ground-truth-safe starts.
        facing: if set, starts head at their constraint up to this error (radians); any
            heading if ``None`` (the paper's protocol).
        hard_facing: heading error of an extra, harder set of rollouts whose starts all head at
            their constraint (the pursuit policy alone fails every one); ``None`` skips it.
        switch_margin: margin above ``delta`` before the filter trusts the task policy (the
            paper's runtime filter uses 0.1).
        fallback_candidates: evenly spaced turn rates in ``[-1, 1]`` the fallback takes instead
            of the actor's action where the critic values one higher
            ([`CriticRefinedActor`][anysafe_trl.modules.CriticRefinedActor]); 0 keeps the actor
            alone (the paper's filter). With candidates, AnySafe with the actor alone is also
            measured, as a reference.
        validation_seed: seed of the validation set's constraint choice and starts.
        test_seed: seed of the test set's constraint choice and starts.
        oracle_candidates: turn rates the ground-truth oracle's fallback tries
            ([`GroundTruthFilter`][anysafe_trl.tasks.dubins.GroundTruthFilter]).
    """

    constraints: int = 50
    headings: int = 6
    half_width: float = 1.1
    grid_resolution: int = 41
    rollouts: int = 250
    facing: float | None = None
    hard_facing: float | None = 0.3
    switch_margin: float = 0.1
    fallback_candidates: int = 9
    validation_seed: int = 0
    test_seed: int = 1
    oracle_candidates: int = 21

    def __post_init__(self) -> None:
        require_counts(self, "constraints", "headings", "grid_resolution", "rollouts")
        if self.validation_seed == self.test_seed:
            raise ValueError(
                "EvaluationConfig: validation_seed and test_seed must differ, got "
                f"{self.validation_seed} for both."
            )
        if self.oracle_candidates < 3 or self.oracle_candidates % 2 == 0:
            raise ValueError(
                "EvaluationConfig: oracle_candidates must be odd and >= 3 (full turns both ways "
                f"and straight), got {self.oracle_candidates}."
            )
        require_positive(self, "half_width")
        if self.fallback_candidates == 1 or self.fallback_candidates < 0:
            raise ValueError(
                "EvaluationConfig: fallback_candidates must be 0 (the actor alone) or at least 2 "
                f"(both ends of [-1, 1]), got {self.fallback_candidates}."
            )


@dataclass(frozen=True)
class DubinsFilterStage(FilterStage):
    """The filter stage of the Dubins recipe: `FilterStage` with its variants and constraint box.

    Args:
        training: networks and reach-avoid DDPG settings. Its ``saturation_penalty`` keeps the
            actor off the action bounds: without it Privileged-Any's actor settles on one
            constant full turn, which keeps far fewer cars safe.
        variants: filters to train and evaluate (``anysafe`` is the method; the others are
            Table I's baselines and Table II's conditioning ablations; ``all`` is every one).
        imagined_envs: imagined rollouts stepped as one batch.
        horizon: imagination horizon (the public code: 16). Each imagined step drifts the
            margin a little below the real one, and the targets chain the steps, so a short
            horizon keeps more of the head-on starts safe (``benchmarks.dubins_recall``
            measures the drift). ``quick``'s value was chosen on the validation episodes over
            three seeds (``benchmarks.training_choices --setting combined``; docs/dubins.md).
        sample: sample the stochastic states in imagination; ``False`` (the default) follows
            the prior means, since the min over time of sampled margins is biased low.
        constraint_half_width: constraints are dataset states with ``|x|, |y|`` at most this
            (the public code: 0.5).
        constraint_bank: constraint images drawn from the training split.
        single_image_starts: start latents encoded from single images, added to the posterior
            latents of the training episodes (states the filter is queried at from one image).
        workers: variants trained at once, each in its own process with one torch thread
            (`run_in_processes`); a bookkeeping setting, so changing
            it retrains nothing.
    """

    training: ReachAvoidTrainingConfig = ReachAvoidTrainingConfig(
        updates=6_000, saturation_penalty=SATURATION_PENALTY
    )
    horizon: int = 2
    constraint_bank: int = 4096
    single_image_starts: int = 16_384
    variants: tuple[Variant | Literal["all"], ...] = ("anysafe",)
    sample: bool = False
    constraint_half_width: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        require_positive(self, "constraint_half_width")

    def selected(self) -> tuple[Variant, ...]:
        """The variants to run, with ``all`` expanded, in report order."""
        if "all" in self.variants:
            return tuple(dict.fromkeys((*TABLE_I, *TABLE_II)))
        return tuple(dict.fromkeys(cast(tuple[Variant, ...], self.variants)))


@dataclass(frozen=True)
class DubinsRecipeConfig(RunOptions):
    """The whole Dubins recipe.

    The run options (``run_dir``, ``redo``, ``device``, ``progress``) come from `RunOptions`.

    Args:
        run_dir: folder holding every stage's artefact (the preset's own default).
        env: the benchmark's parameters.
        collect: the dataset stage.
        ground_truth: the ground-truth stage.
        world_model: the world model's sizes and training; its ``image_size`` is replaced by
            the env's.
        projector: the failure projector's training.
        label_bandwidth: a width: the projector's label is the Gaussian kernel of the two
            cars' distance ``d`` with that width (`position_kernel_similarity`); ``None``: the
            paper's ``1 - d / sqrt(2)``. The kernel's slope is steepest at ``d`` equal to
            the width, 0.5 m here: the failure radius, so the calibrated set's edge falls
            where the label changes fastest.
        calibration: the calibration stage (its ``eps`` is the ground truth's).
        filter: the safety filters' training.
        evaluation: the evaluation protocol.
        stages: stages to run, in pipeline order.
    """

    run_dir: Path = Path("runs/dubins-quick")
    env: DubinsCarParams = DubinsCarParams()
    collect: CollectConfig = CollectConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(
            stoch_dim=32,
            deter_dim=256,
            hidden_dim=256,
            channels=16,
            grayscale=True,
            reconstruction_size=32,
        ),
        WorldModelTrainingConfig(steps=5100, foreground_weight=20.0),
    )
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(steps=6000)
    label_bandwidth: float | None = 0.5
    calibration: CalibrationConfig = CalibrationConfig()
    filter: DubinsFilterStage = DubinsFilterStage()
    evaluation: EvaluationConfig = EvaluationConfig()
    stages: tuple[Stage, ...] = get_args(Stage)

    def __post_init__(self) -> None:
        super().__post_init__()
        replace(self.world_model.model, image_size=self.env.image_size)  # checks the size
        if self.label_bandwidth is not None and not self.label_bandwidth > 0:
            raise ValueError(f"label_bandwidth must be None or > 0, got {self.label_bandwidth!r}.")
        held_out = min(self.collect.val_episodes, self.collect.test_episodes)
        rows = held_out * (self.env.max_steps + 1)
        if self.evaluation.constraints > rows:
            raise ValueError(
                f"evaluation.constraints {self.evaluation.constraints} is more than the {rows} "
                f"images the smaller held-out split can hold ({held_out} episodes of at most "
                f"{self.env.max_steps + 1} images); ask for fewer or collect more episodes."
            )
        if self.ground_truth.eps not in self.calibration.eps_values:
            raise ValueError(
                f"calibration.eps_values {self.calibration.eps_values} must include the ground "
                f"truth's eps {self.ground_truth.eps}: it is the filter's main threshold."
            )


PRESETS: dict[str, tuple[str, DubinsRecipeConfig]] = {
    "smoke": (
        "CI check of the whole pipeline in a few minutes; its numbers mean nothing.",
        DubinsRecipeConfig(
            run_dir=Path("runs/dubins-smoke"),
            collect=CollectConfig(
                train_episodes=24, val_episodes=4, calibration_episodes=120, test_episodes=4
            ),
            ground_truth=GroundTruthConfig(grid=AvoidGrid(extent=2.4, num_xy=49, num_theta=24)),
            world_model=WorldModelStage(
                model=RSSMConfig(
                    stoch_dim=8,
                    deter_dim=32,
                    hidden_dim=32,
                    channels=4,
                    grayscale=True,
                    reconstruction_size=32,
                ),
                training=WorldModelTrainingConfig(
                    steps=4, batch_size=4, slice_len=8, checkpoint_every=2, image_every=2
                ),
            ),
            projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
            calibration=CalibrationConfig(alpha=0.1, pairs=20),
            evaluation=EvaluationConfig(constraints=3, grid_resolution=9, rollouts=6),
            filter=DubinsFilterStage(
                training=replace(SMOKE_REACH_AVOID, saturation_penalty=SATURATION_PENALTY),
                imagined_envs=16,
                horizon=4,
                constraint_bank=64,
                single_image_starts=64,
            ),
        ),
    ),
    "quick": (
        "The default: a full run on a 2-core CPU.",
        DubinsRecipeConfig(),
    ),
    "paper": (
        "The paper's scale (128x128 images, 4000 training episodes), for a GPU machine.",
        DubinsRecipeConfig(
            run_dir=Path("runs/dubins-paper"),
            env=DubinsCarParams(image_size=128),
            world_model=WorldModelStage(
                model=RSSMConfig(
                    image_size=128, stoch_dim=32, deter_dim=512, hidden_dim=512, channels=32
                ),
                training=WorldModelTrainingConfig(
                    steps=10_000, batch_size=16, slice_len=64, lr=1e-4
                ),
            ),
            collect=CollectConfig(
                train_episodes=4000, val_episodes=200, calibration_episodes=3000, test_episodes=200
            ),
            # nothing was chosen at this scale: it keeps the settings quick had before
            label_bandwidth=0.35,
            filter=DubinsFilterStage(
                training=ReachAvoidTrainingConfig(
                    updates=12_000, saturation_penalty=SATURATION_PENALTY
                ),
                horizon=4,
            ),
        ),
    ),
}
