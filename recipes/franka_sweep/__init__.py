"""The Franka sweep recipe: ``python -m recipes.franka_sweep [smoke|quick|paper] [--options]``."""

from recipes.franka_sweep.config import PRESETS, FrankaSweepRecipeConfig, SweepCollectConfig
from recipes.franka_sweep.pipeline import RECIPE, STAGES, run

__all__ = ["PRESETS", "RECIPE", "STAGES", "FrankaSweepRecipeConfig", "SweepCollectConfig", "run"]
