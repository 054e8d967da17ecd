"""The pipeline a task runs: shared stages, the `Task` base class, run folders and the CLI.

A task supplies what differs (its data, labels, constraint bank, filter envs and evaluation)
through the `Task` base class; `Recipe` binds the shared stages to it (collect, world model,
projector, calibration, filters, evaluation, report). Each stage caches its artefact in the
run folder with a record of what it was made from, so a rerun remakes only what is stale.
`run_recipe` is the command line of a recipe: a preset, then overrides of its fields.

The repository's recipes (`recipes/dubins`, `recipes/franka_sweep`, `recipes/point_mass`) are
built on this module only; a task of your own is built the same way in your own project.
"""

from anysafe_trl.pipeline.artefacts import RunArtefacts
from anysafe_trl.pipeline.cache import StageCache
from anysafe_trl.pipeline.cli import recipe_config, run_recipe
from anysafe_trl.pipeline.config import FilterStage, RunOptions, WorldModelStage
from anysafe_trl.pipeline.defaults import AnySafeConfig, AnySafeDefaults, ConstraintBank
from anysafe_trl.pipeline.graph import StageRecord, StageSpec
from anysafe_trl.pipeline.recipe import Recipe
from anysafe_trl.pipeline.runs import encode_rows, load_metrics
from anysafe_trl.pipeline.stages import bank_rows, imagination_env, start_latents
from anysafe_trl.pipeline.task import (
    CalibrationFile,
    FilterVariant,
    PipelineConfig,
    ProjectorJob,
    StageSettings,
    Task,
)

__all__ = [
    "AnySafeConfig",
    "AnySafeDefaults",
    "CalibrationFile",
    "ConstraintBank",
    "FilterStage",
    "FilterVariant",
    "PipelineConfig",
    "ProjectorJob",
    "Recipe",
    "RunArtefacts",
    "RunOptions",
    "StageCache",
    "StageRecord",
    "StageSettings",
    "StageSpec",
    "Task",
    "WorldModelStage",
    "bank_rows",
    "encode_rows",
    "imagination_env",
    "load_metrics",
    "recipe_config",
    "run_recipe",
    "start_latents",
]
