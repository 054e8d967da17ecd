"""Show the installed anysafe_trl's version in the footer of every page."""

from __future__ import annotations

import anysafe_trl


def on_config(config, **kwargs):
    """Set the footer line to the package name, its version and its license."""
    config["copyright"] = f"anysafe_trl {anysafe_trl.__version__} · MIT license"
    return config
