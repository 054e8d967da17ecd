"""The Dubins recipe: ``python -m recipes.dubins [smoke|quick|paper] [--options]``.

Without a preset name the ``quick`` preset runs; options after the preset override its fields
(``python -m recipes.dubins quick --help`` lists them).
"""

import sys

import tyro

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.data import DatasetError
from recipes.dubins.config import PRESETS
from recipes.dubins.pipeline import run


def main(argv: list[str] | None = None) -> None:
    """Parse a preset and its overrides, then run the recipe."""
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] not in (*PRESETS, "-h", "--help"):
        args = ["quick", *args]
    defaults = {name: config for name, (_, config) in PRESETS.items()}
    descriptions = {name: text for name, (text, _) in PRESETS.items()}
    preset_type = tyro.extras.subcommand_type_from_defaults(defaults, descriptions)
    config = tyro.cli(preset_type, args=args, default=defaults["quick"], description=__doc__)
    try:
        run(config)
    except (DatasetError, CheckpointError) as err:
        sys.exit(f"error: {err}")


if __name__ == "__main__":
    main()
