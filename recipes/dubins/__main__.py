"""The Dubins recipe: ``python -m recipes.dubins [smoke|quick|paper] [--options]``.

Without a preset name the ``quick`` preset runs; options after the preset override its fields
(``python -m recipes.dubins quick --help`` lists them).
"""

from anysafe_trl.pipeline.cli import run_recipe
from recipes.dubins.config import PRESETS
from recipes.dubins.pipeline import run


def main(argv: list[str] | None = None) -> None:
    """Parse a preset and its overrides, then run the recipe."""
    run_recipe(PRESETS, run, __doc__, argv)


if __name__ == "__main__":
    main()
