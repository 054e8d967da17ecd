"""The Dubins recipe's pipeline: the shared stages bound to its task, and its ground truth."""

from anysafe_trl.pipeline.stages import Recipe
from recipes.dubins.task import TASK, ground_truth

RECIPE = Recipe(TASK, {"ground_truth": ground_truth})
STAGES = RECIPE.stages
run = RECIPE.run
