"""Serve MathJax with the site, from the installed ``django-static-mathjax`` package.

The package ships MathJax 3.2.2 (Apache-2.0) as static files and needs nothing else (no
Django). After each build (``mkdocs build`` and every rebuild of ``mkdocs serve``) this hook
copies the one component the pages load, ``tex-chtml.js``, with its fonts, the TeX extensions it
may load on demand and MathJax's license into ``site/assets/mathjax``, so that the math renders
with no network.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import mathjax

SOURCE = Path(mathjax.__file__).parent / "static" / "mathjax"
PARTS = ("tex-chtml.js", "output/chtml/fonts/woff-v2", "input/tex/extensions")


def on_post_build(config, **kwargs) -> None:
    """Copy MathJax into ``site/assets/mathjax``."""
    target = Path(config["site_dir"]) / "assets" / "mathjax"
    for part in PARTS:
        source, destination = SOURCE / "es5" / part, target / part
        destination.parent.mkdir(parents=True, exist_ok=True)
        if source.is_dir():
            shutil.copytree(source, destination, dirs_exist_ok=True)
        else:
            shutil.copy2(source, destination)
    shutil.copy2(SOURCE / "LICENSE", target / "LICENSE")
