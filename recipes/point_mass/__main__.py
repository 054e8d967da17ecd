"""The point-mass recipe: ``python -m recipes.point_mass [smoke|quick] [--options]``."""

from anysafe_trl.pipeline.cli import run_recipe
from recipes.point_mass.recipe import PRESETS, RECIPE

if __name__ == "__main__":
    run_recipe(PRESETS, RECIPE.run, __doc__)
