"""The point-mass recipe: ``python -m recipes.point_mass [smoke|quick] [--options]``."""

from anysafe_trl.pipeline.cli import run_recipe
from recipes.point_mass.config import PRESETS
from recipes.point_mass.pipeline import run


def main(argv: list[str] | None = None) -> None:
    """Parse a preset and its overrides, then run the recipe."""
    run_recipe(PRESETS, run, __doc__, argv)


if __name__ == "__main__":
    main()
