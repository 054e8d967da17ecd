"""Command line of the Dubins recipe: ``python -m recipes.dubins [smoke|quick|paper] ...``."""

import tyro

from recipes.dubins.config import PRESETS
from recipes.dubins.pipeline import run


def main() -> None:
    """Parse a preset and its overrides, then run the recipe."""
    defaults = {name: config for name, (_, config) in PRESETS.items()}
    descriptions = {name: text for name, (text, _) in PRESETS.items()}
    preset_type = tyro.extras.subcommand_type_from_defaults(defaults, descriptions)
    run(tyro.cli(preset_type, default=defaults["quick"], description=__doc__))


if __name__ == "__main__":
    main()
