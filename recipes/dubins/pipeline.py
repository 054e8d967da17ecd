"""The Dubins recipe's pipeline: the shared stages bound to its task, and its own stages."""

from anysafe_trl.pipeline import Recipe
from recipes.dubins.config import DubinsRecipeConfig
from recipes.dubins.task import TASK, own_stages

RECIPE: Recipe[DubinsRecipeConfig] = Recipe(TASK, own_stages())
STAGES = RECIPE.stages
run = RECIPE.run
