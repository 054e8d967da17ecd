"""The Dubins car recipe: ``python -m recipes.dubins [smoke|quick|paper] [--options]``."""

from recipes.dubins.config import PRESETS, CollectConfig, DubinsRecipeConfig, GroundTruthConfig
from recipes.dubins.pipeline import STAGES, run

__all__ = [
    "PRESETS",
    "STAGES",
    "CollectConfig",
    "DubinsRecipeConfig",
    "GroundTruthConfig",
    "run",
]
