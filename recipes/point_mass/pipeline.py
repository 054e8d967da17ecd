"""The point-mass recipe's pipeline: the shared stages, bound to its task."""

from anysafe_trl.pipeline import Recipe
from recipes.point_mass.config import PointMassRecipeConfig
from recipes.point_mass.task import PointMassTask

RECIPE: Recipe[PointMassRecipeConfig] = Recipe(PointMassTask())
STAGES = RECIPE.stages
run = RECIPE.run
