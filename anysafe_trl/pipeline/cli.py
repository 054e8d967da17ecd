"""The command line shared by the recipes: a preset name, then overrides of its fields."""

from __future__ import annotations

import errno
import signal
import sys
from collections.abc import Callable
from typing import Any

import tyro

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.data import DatasetError
from anysafe_trl.pipeline.provenance import ArtefactChanged, RecordUnreadable
from anysafe_trl.pipeline.runs import RunFolderBusy, RunFolderUnusable


def run_recipe(
    presets: dict[str, tuple[str, Any]],
    run: Callable[[Any], Any],
    description: str,
    argv: list[str] | None = None,
) -> None:
    """Parse ``[preset] [--options]`` (``quick`` when no preset is named) and run the recipe.

    A dataset, checkpoint, artefact or record of inputs that is corrupt or does not match the
    configuration, a full disk, an unknown preset or setting, and a run folder that is in use
    by another process, is a file or cannot be written end the program with a one-line message
    instead of a traceback. Ctrl-C and SIGTERM end it with a short
    message saying that what was saved is kept and how to resume, and exit codes 130 and 143,
    so that a scheduler sees the run as unfinished.
    """
    config = recipe_config(presets, sys.argv[1:] if argv is None else argv, description)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        run(config)
    except (
        DatasetError,
        CheckpointError,
        RunFolderBusy,
        RunFolderUnusable,
        ArtefactChanged,
        RecordUnreadable,
    ) as err:
        sys.exit(f"error: {err}")
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        sys.exit(f"error: the disk is full ({err}); free some space and run again to resume.")
    except KeyboardInterrupt as interrupt:
        code = 143 if isinstance(interrupt, _Terminated) else 130
        print(
            f"\ninterrupted: finished stages and the last checkpoint are kept in "
            f"{config.run_dir}; run the same command again to resume.",
            file=sys.stderr,
        )
        sys.exit(code)
    finally:
        signal.signal(signal.SIGTERM, previous)


def recipe_config(
    presets: dict[str, tuple[str, Any]], args: list[str], description: str = ""
) -> Any:
    """The configuration that ``[preset] [--options]`` names (``quick`` when no preset is named).

    What the recipes' command line parses, for tools that run a recipe and then read its run
    folder with the same configuration.

    Args:
        presets: per preset name, its description and its configuration.
        args: the command line after the program name.
        description: the help text's description.

    Returns:
        The preset's configuration with the options applied. An unknown preset ends the program
        with a one-line message.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class Config:
        ...     steps: int = 100
        >>> presets = {"smoke": ("seconds", Config(steps=2)), "quick": ("the default", Config())}
        >>> recipe_config(presets, ["smoke", "--steps", "3"]).steps
        3
        >>> recipe_config(presets, []).steps
        100
    """
    if args and not args[0].startswith("-") and args[0] not in presets:
        sys.exit(f"error: unknown preset {args[0]!r}; the presets are {', '.join(presets)}.")
    if not args or args[0] not in (*presets, "-h", "--help"):
        args = ["quick", *args]
    defaults = {name: config for name, (_, config) in presets.items()}
    descriptions = {name: text for name, (text, _) in presets.items()}
    preset_type = tyro.extras.subcommand_type_from_defaults(defaults, descriptions)
    return tyro.cli(preset_type, args=args, default=defaults["quick"], description=description)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, delivered as an interrupt so that it unwinds like Ctrl-C."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated
