"""The Franka sweep recipe's pipeline: the shared stages, bound to its task, and its scenes."""

from anysafe_trl.pipeline import Recipe
from recipes.franka_sweep.config import FrankaSweepRecipeConfig
from recipes.franka_sweep.task import TASK, own_stages

RECIPE: Recipe[FrankaSweepRecipeConfig] = Recipe(TASK, own_stages())
STAGES = RECIPE.stages
run = RECIPE.run
