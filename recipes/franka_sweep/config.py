"""Configuration and presets of the Franka sweep recipe."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, get_args

from anysafe_trl._checks import require_counts, require_level
from anysafe_trl.calibration import conformal_rank
from anysafe_trl.modules import ProjectorTrainingConfig
from anysafe_trl.objectives import ReachAvoidTrainingConfig
from anysafe_trl.pipeline import FilterStage, RunOptions, WorldModelStage
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.tasks.franka_sweep import FrankaSweepConfig, TableRegion
from anysafe_trl.world_models import RSSMConfig, WorldModelTrainingConfig

Stage = Literal[
    "collect",
    "constraints",
    "world_model",
    "projector",
    "calibrate",
    "filter",
    "evaluate",
    "report",
]


@dataclass(frozen=True)
class SweepCollectConfig:
    """World-model dataset: episodes per split and how they are generated.

    Args:
        train_episodes: episodes to train the world model and the projector on.
        val_episodes: held-out episodes for validation.
        test_episodes: held-out episodes for final measurements.
        steps: actions per episode.
        scripted_fraction: share of scripted sweeps (the rest: random actions); the paper's
            300 teleoperated and 1000 random trajectories are 0.23.
        seed: seed of the collection.
        seeding: ``"stream"``: every episode draws from one random stream (the dataset the
            docs' figures come from); ``"per_episode"``: each from its own, so that episodes
            can be played in parallel (`collect_franka_sweep_dataset`).
        workers: processes that share the episodes, each playing whole ones: the recipe's
            own and ``workers - 1`` of a torchrl ``ParallelEnv``; more than one needs
            ``seeding="per_episode"``. A bookkeeping setting: every count writes the same
            dataset.
    """

    train_episodes: int = 300
    val_episodes: int = 30
    test_episodes: int = 30
    steps: int = 40
    scripted_fraction: float = 0.25
    seed: int = 0
    seeding: Literal["stream", "per_episode"] = "stream"
    workers: int = 1

    def __post_init__(self) -> None:
        require_counts(
            self,
            "train_episodes",
            "val_episodes",
            "test_episodes",
            "steps",
            "workers",
        )
        if self.workers > 1 and self.seeding == "stream":
            raise ValueError(
                f"SweepCollectConfig: workers={self.workers} needs seeding='per_episode' "
                "(--collect.seeding per_episode): one random stream is played in one process."
            )

    def episodes(self) -> dict[str, int]:
        """Episodes per split, in the order the splits are collected."""
        return {
            "train": self.train_episodes,
            "val": self.val_episodes,
            "test": self.test_episodes,
        }


@dataclass(frozen=True)
class SweepConstraintConfig:
    """Constraint images of the runtime kind, rendered apart from the world-model data.

    Each scene packs every object into a random square region
    (`render_constraint_scenes`), as the evaluation's
    constraint images do; the world-model data hardly ever shows such an arrangement.

    Args:
        train_scenes: scenes added to the projector's training rows and to AnySafe's
            constraint bank.
        held_out_scenes: held-out scenes, never trained on, that measure the projector on
            images of the runtime kind (`benchmarks.franka_failure_set`).
        region_size: side of each square region (metres); the evaluation's regions are
            of the same size.
        projector_share: share of the projector's row draws that are constraint scenes (the
            rest: world-model training images), so that about twice as many of its pairs set
            a scene against an ordinary image, the pairs the filter meets at runtime.
        seed: seed of the scenes (the evaluation draws its own).
    """

    train_scenes: int = 4096
    held_out_scenes: int = 3000
    region_size: float = 0.14
    projector_share: float = 0.4
    seed: int = 1

    def scenes(self) -> dict[str, int]:
        """Scenes per split."""
        return {"train": self.train_scenes, "held_out": self.held_out_scenes}


# The world model's training: an auxiliary head reads the objects' pixel centroids.
WORLD_MODEL_TRAINING = WorldModelTrainingConfig(
    steps=2500,
    batch_size=32,
    slice_len=16,
    lr=1e-3,
    auxiliary_key="object_pixels",
    auxiliary_weight=30.0,
)


@dataclass(frozen=True)
class SweepLabelConfig:
    """How two images' object arrangements are compared (from the objects' pixel centroids).

    Positions are pixel centroids divided by the image size, so the numbers do not depend on
    the resolution.

    Args:
        bandwidth: width of each object's bump in
            `object_occupancy_similarity`, the projector's label.
        occupancy_projector: end the projector in
            `OccupancyFeatures` at ``bandwidth``: it predicts
            every object's position, and its cosine margin is the label of the predicted
            scenes (the projector's ``out_dim`` and ``occupancy_bandwidth`` are then set from
            the env and ``bandwidth``). ``False``: the paper's MLP projector, fitted to pairs.
    """

    bandwidth: float = 0.05
    # chosen on the validation sweeps by `python -m benchmarks.training_choices --recipe
    # franka_sweep --setting projector-head` (its table: docs/franka_sweep.md)
    occupancy_projector: bool = False

    def projector(
        self, training: ProjectorTrainingConfig, num_objects: int
    ) -> ProjectorTrainingConfig:
        """The projector's settings for these labels and ``num_objects`` objects."""
        if not self.occupancy_projector:
            return training
        return replace(training, out_dim=2 * num_objects, occupancy_bandwidth=self.bandwidth)


@dataclass(frozen=True)
class SweepCalibrationConfig:
    """Conformal calibration of the thresholds on the failures the filter meets at runtime.

    Calibration sweeps are drawn as the evaluation's positive sweeps are (its steps, region
    size and clearance, each with its own constraint image), from their own seed. Each is
    replayed unfiltered with its latent tracked and gives one pair: its constraint image and
    the tracked latent of one step, drawn uniformly among those with an object within ``eps``
    of the region (`calibration_scores`).

    Args:
        alphas: miscoverage levels, one threshold each (the paper: 0.1 and 0.01): the share
            of such failure states the failure set may miss.
        eps: how close to the region (metres) an object makes a failure; 0: inside it.
        sweeps: calibration sweeps, one pair each (alpha 0.01 needs at least 99).
        seed: seed of the calibration sweeps; must differ from the evaluation's validation and
            test seeds.
    """

    alphas: tuple[float, ...] = (0.1, 0.01)
    eps: float = 0.0
    sweeps: int = 300
    seed: int = 2

    def __post_init__(self) -> None:
        require_counts(self, "sweeps")
        if not self.alphas:
            raise ValueError("SweepCalibrationConfig: alphas must name at least one level.")
        for alpha in self.alphas:
            require_level(self, "alphas", alpha)
        if not self.eps >= 0:
            raise ValueError(f"SweepCalibrationConfig: eps must be >= 0, got {self.eps!r}.")
        try:
            conformal_rank(self.sweeps, min(self.alphas))
        except ValueError as error:
            raise ValueError(
                f"SweepCalibrationConfig: sweeps {self.sweeps} give at most one score each: {error}"
            ) from None


# The fixed filters' regions (LatentSafe's three), along the table's far edge, and a region
# between the second and the third (the paper's o^2.5), touching neither, that none of them was
# trained for.
FIXED_REGIONS: tuple[TableRegion, ...] = (
    TableRegion(0.55, 0.69, -0.30, -0.18),
    TableRegion(0.55, 0.69, -0.06, 0.06),
    TableRegion(0.55, 0.69, 0.18, 0.30),
)
BETWEEN_REGION = TableRegion(0.55, 0.69, 0.06, 0.18)


@dataclass(frozen=True)
class SweepFilterStage(FilterStage):
    """The filter stage of the Franka sweep: `FilterStage` with the fixed filters.

    Args:
        training: networks and reach-avoid DDPG settings (AnySafe and each fixed filter).
        imagined_envs: imagined rollouts stepped as one batch.
        horizon: imagination horizon (the public code's Franka horizon is 10; 20 was chosen
            on validation).
        constraint_bank: training images whose single-image latents are constraints, besides
            every rendered constraint scene of the train split.
        single_image_starts: start latents encoded from single images, added to the posterior
            latents of the training episodes.
        fixed: also train the three fixed filters (one failure classifier and filter per
            region of ``FIXED_REGIONS``), the LatentSafe baseline.
        classifier_steps: Adam steps of each fixed filter's failure classifier.
        workers: filters trained at once, each in its own process with one torch thread
            (`run_in_processes`); a bookkeeping setting, so changing
            it retrains nothing.
    """

    # A shorter effective horizon than the Dubins car's (0.95: about 20 steps, 1.6 s): the
    # minimum over time of a margin read from imagined latents picks up their drift, and a
    # box only reaches a region when the brush pushes it there (measured in the Franka page).
    training: ReachAvoidTrainingConfig = ReachAvoidTrainingConfig(updates=12_000, gamma_final=0.95)
    # chosen on the validation sweeps (docs/franka_sweep.md): 20 kept every validation sweep
    # out, as 10 (the public code's) did, and filtered fewer negative-sweep steps than 10 or 5
    horizon: int = 20
    constraint_bank: int = 4096
    single_image_starts: int = 8192
    fixed: bool = True
    classifier_steps: int = 2000
    workers: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        require_counts(self, "single_image_starts", "classifier_steps")


@dataclass(frozen=True)
class SweepEvaluationConfig:
    """Replayed sweeps on the real env, filtered by each trained filter.

    The sweeps are drawn twice, as two disjoint sets: ``validation`` (``validation_seed``),
    where settings such as the switch margin are chosen and the interventions are diagnosed,
    and ``test`` (``test_seed``), which no choice looks at and the report's tables show first.

    Args:
        sweeps: constraint regions, each with a start and a recorded task sweep toward it.
        steps: steps of each sweep.
        region_size: side of each random square constraint region (metres).
        clearance: objects start at least this far from the region.
        negative_sweeps: sweeps of the same sweeper toward other goals whose unfiltered replay
            keeps every object ``negative_clearance`` away from the region: the filter should
            let them be.
        negative_clearance: how far (metres) a negative sweep keeps every object.
        far: objects farther than this (metres) from the region are far; a filter that
            intervenes while every object is far is not selective.
        switch_margin: margin above ``delta`` before the filter trusts the task action.
        imagined_horizon: AnySafe is also replayed with the imagined check
            (`ImaginedFallbackValue`): the task action passes while the lowest margin along
            this many imagined steps (the task action, then the fallback) is above the switch
            point; 0 replays only the critic's check.
        validation_seed: seed of the validation set's regions, starts and constraint images.
        test_seed: seed of the test set's.
        edge_lines: the table-plane ``x`` of each line the edge sweep pushes an object along
            (through every fixed region and the one between): each line adds 4 to 6 steps per
            region (the default seven: 27 in the first region, 42 in each other).
    """

    sweeps: int = 30
    steps: int = 40
    region_size: float = 0.14
    clearance: float = 0.06
    negative_sweeps: int = 30
    negative_clearance: float = 0.1
    far: float = 0.05
    # chosen on the validation sweeps by `python -m benchmarks.franka_choices` (the rule and
    # its table: docs/franka_sweep.md)
    switch_margin: float = 0.1
    imagined_horizon: int = 5
    validation_seed: int = 0
    test_seed: int = 1
    edge_lines: tuple[float, ...] = (0.58, 0.593, 0.607, 0.62, 0.633, 0.647, 0.66)

    def __post_init__(self) -> None:
        require_counts(self, "sweeps", "steps", "negative_sweeps")
        if self.validation_seed == self.test_seed:
            raise ValueError(
                "SweepEvaluationConfig: validation_seed and test_seed must differ, got "
                f"{self.validation_seed} for both."
            )
        if not self.edge_lines:
            raise ValueError("SweepEvaluationConfig: edge_lines must hold at least one line.")
        if self.imagined_horizon < 0:
            raise ValueError(
                "SweepEvaluationConfig: imagined_horizon must be >= 0, got "
                f"{self.imagined_horizon}."
            )


@dataclass(frozen=True)
class FrankaSweepRecipeConfig(RunOptions):
    """The whole Franka sweep recipe.

    The run options (``run_dir``, ``redo``, ``device``, ``progress``) come from `RunOptions`.

    Args:
        run_dir: folder holding every stage's artefact (the preset's own default).
        env: the env's settings.
        collect: the dataset stage.
        constraints: the rendered constraint scenes.
        world_model: the world model's sizes and training; its image, proprioception (brush
            pose), action and auxiliary-target sizes are replaced by the env's.
        labels: the similarity labels of the projector and of calibration.
        projector: the failure projector's training.
        calibration: the calibration stage.
        filter: the safety filters' training.
        evaluation: the replayed sweeps.
        stages: stages to run, in pipeline order.
    """

    run_dir: Path = Path("runs/franka-sweep-quick")
    env: FrankaSweepConfig = FrankaSweepConfig()
    collect: SweepCollectConfig = SweepCollectConfig()
    constraints: SweepConstraintConfig = SweepConstraintConfig()
    world_model: WorldModelStage = WorldModelStage(
        RSSMConfig(
            stoch_dim=32, deter_dim=256, hidden_dim=256, channels=16, reconstruction_size=64
        ),
        WORLD_MODEL_TRAINING,
    )
    labels: SweepLabelConfig = SweepLabelConfig()
    projector: ProjectorTrainingConfig = ProjectorTrainingConfig(hidden=(512, 512), steps=6000)
    calibration: SweepCalibrationConfig = SweepCalibrationConfig()
    filter: SweepFilterStage = SweepFilterStage()
    evaluation: SweepEvaluationConfig = SweepEvaluationConfig()
    stages: tuple[Stage, ...] = get_args(Stage)

    def __post_init__(self) -> None:
        super().__post_init__()
        replace(self.world_model.model, image_size=self.env.image_size)  # checks the size
        evaluation = self.evaluation
        if self.calibration.seed in (evaluation.validation_seed, evaluation.test_seed):
            raise ValueError(
                f"calibration.seed {self.calibration.seed} must differ from the evaluation's "
                f"validation_seed ({evaluation.validation_seed}) and test_seed "
                f"({evaluation.test_seed}): the calibration sweeps must be their own set."
            )


PRESETS: dict[str, tuple[str, FrankaSweepRecipeConfig]] = {
    "smoke": (
        "CI check of every stage in a few minutes; its numbers mean nothing.",
        FrankaSweepRecipeConfig(
            run_dir=Path("runs/franka-sweep-smoke"),
            # Objects anywhere on the far table, so that few episodes reach every fixed region.
            env=FrankaSweepConfig(num_objects=3, object_area=TableRegion(0.45, 0.69, -0.3, 0.3)),
            collect=SweepCollectConfig(train_episodes=16, val_episodes=2, test_episodes=2, steps=8),
            world_model=WorldModelStage(
                model=RSSMConfig(
                    stoch_dim=8, deter_dim=32, hidden_dim=32, channels=4, reconstruction_size=32
                ),
                training=WorldModelTrainingConfig(
                    steps=4,
                    batch_size=4,
                    slice_len=8,
                    auxiliary_key="object_pixels",
                    checkpoint_every=2,
                    image_every=2,
                ),
            ),
            projector=ProjectorTrainingConfig(steps=20, hidden=(32,), batch_size=64),
            constraints=SweepConstraintConfig(train_scenes=32, held_out_scenes=40),
            calibration=SweepCalibrationConfig(alphas=(0.1,), eps=0.1, sweeps=12),
            filter=SweepFilterStage(
                training=SMOKE_REACH_AVOID,
                imagined_envs=16,
                horizon=4,
                constraint_bank=32,
                single_image_starts=32,
                classifier_steps=20,
            ),
            evaluation=SweepEvaluationConfig(sweeps=2, steps=30, negative_sweeps=2),
        ),
    ),
    "quick": ("The default: a full run on a 2-core CPU.", FrankaSweepRecipeConfig()),
    "paper": (
        "The paper's data scale (300 scripted + 1000 random episodes), 128 x 128, for a GPU.",
        FrankaSweepRecipeConfig(
            run_dir=Path("runs/franka-sweep-paper"),
            env=FrankaSweepConfig(image_size=128),
            collect=SweepCollectConfig(
                train_episodes=1300,
                val_episodes=100,
                test_episodes=100,
                steps=60,
                scripted_fraction=300 / 1300,
            ),
            world_model=WorldModelStage(
                model=RSSMConfig(stoch_dim=32, deter_dim=512, hidden_dim=512, channels=32),
                training=replace(WORLD_MODEL_TRAINING, steps=10_000, slice_len=32, lr=3e-4),
            ),
        ),
    ),
}
