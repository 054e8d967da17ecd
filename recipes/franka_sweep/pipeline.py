"""The Franka sweep recipe's pipeline: the shared stages, bound to its task, and its scenes."""

from anysafe_trl.pipeline.stages import Recipe
from recipes.franka_sweep.task import TASK, constraints

RECIPE = Recipe(TASK, {"constraints": constraints})
STAGES = RECIPE.stages
run = RECIPE.run
