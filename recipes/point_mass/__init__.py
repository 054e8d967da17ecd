"""The point-mass recipe: ``python -m recipes.point_mass [smoke|quick] [--options]``."""

from recipes.point_mass.config import PRESETS, PointMassRecipeConfig
from recipes.point_mass.pipeline import RECIPE, STAGES, run

__all__ = ["PRESETS", "RECIPE", "STAGES", "PointMassRecipeConfig", "run"]
