"""The point-mass recipe: ``python -m recipes.point_mass [smoke|quick] [--options]``."""

from recipes.point_mass.recipe import PRESETS, RECIPE, PointMassRecipeConfig

__all__ = ["PRESETS", "RECIPE", "PointMassRecipeConfig"]
