"""The command line shared by the recipes: a preset name, then overrides of its fields."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import tyro

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.data import DatasetError


def run_recipe(
    presets: dict[str, tuple[str, Any]],
    run: Callable[[Any], Any],
    description: str,
    argv: list[str] | None = None,
) -> None:
    """Parse ``[preset] [--options]`` (``quick`` when no preset is named) and run the recipe.

    A dataset or checkpoint that does not match the configuration ends the program with its
    message instead of a traceback.
    """
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] not in (*presets, "-h", "--help"):
        args = ["quick", *args]
    defaults = {name: config for name, (_, config) in presets.items()}
    descriptions = {name: text for name, (text, _) in presets.items()}
    preset_type = tyro.extras.subcommand_type_from_defaults(defaults, descriptions)
    config = tyro.cli(preset_type, args=args, default=defaults["quick"], description=description)
    try:
        run(config)
    except (DatasetError, CheckpointError) as err:
        sys.exit(f"error: {err}")
