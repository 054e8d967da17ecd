"""The Dubins car recipe: ``python -m recipes.dubins [smoke|quick|paper] [--options]``."""

from recipes.dubins.config import PRESETS, CollectConfig, DubinsRecipeConfig, GroundTruthConfig
from recipes.dubins.pipeline import RECIPE, STAGES, run

__all__ = [
    "PRESETS",
    "RECIPE",
    "STAGES",
    "CollectConfig",
    "DubinsRecipeConfig",
    "GroundTruthConfig",
    "run",
]
