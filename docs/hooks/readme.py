"""Serve the repository's README as the docs page ``readme.md``, its links made site-relative.

The README links the docs sources (``docs/concepts.md``, ...), so that it reads in the
repository; on the site the same links drop the ``docs/`` prefix. Home links this page, so the
README and Home link each other with no repository URL.
"""

from __future__ import annotations

from pathlib import Path


def on_page_markdown(markdown, page, config, files):
    """Replace the placeholder ``readme.md`` with the README."""
    if page.file.src_uri != "readme.md":
        return markdown
    readme = Path(config["config_file_path"]).parent / "README.md"
    return readme.read_text(encoding="utf-8").replace("](docs/", "](")
