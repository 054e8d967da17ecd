r"""Scan the built site for what a reader would see broken, beyond what ``mkdocs --strict`` checks.

``python docs/check_site.py [SITE]`` (``site`` by default), after ``mkdocs build --strict``.
It fails, listing each page and what it found, on:

- raw Sphinx roles (``:class:``, ``:func:``, ``:meth:`` ...), which mkdocstrings leaves as text;
- raw TeX (``\(``, ``\[``, ``$$``) outside the math containers MathJax renders;
- Returns tables whose name column is empty or holds prose (``A``, ``The``): a description
  with a colon that the docstring parser took for a name;
- scripts and stylesheets loaded from another site (a CDN): offline, the page would show raw
  TeX or lose its styles (the theme's web fonts are off, `theme.font: false`);
- a page with math whose MathJax script is missing from the site.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

RAW_ROLE = re.compile(r":(?:class|func|meth|attr|mod|exc|data|obj|ref):(?:`|<code>)")
MATH_CONTAINER = re.compile(r'<(span|div) class="arithmatex">.*?</\1>', re.DOTALL)
CODE = re.compile(r"<(pre|code)\b.*?</\1>", re.DOTALL)
RAW_TEX = re.compile(r"\\\(|\\\[|\$\$")
RETURNS_TABLE = re.compile(
    r'<span class="doc-section-title">Returns:</span></p>\s*<table>(.*?)</table>', re.DOTALL
)
FIRST_CELL = re.compile(r'<tr class="doc-section-item">\s*<td>(.*?)</td>', re.DOTALL)
PROSE_NAMES = {"", "A", "An", "The"}
REMOTE_ASSET = re.compile(
    r'<(?:script|link)\b[^>]*\b(?:src|href)="((?:https?:)?//[^"]+)"[^>]*>', re.IGNORECASE
)
MATHJAX_SCRIPT = re.compile(r'<script\b[^>]*\bsrc="([^"]*tex-chtml\.js)"')


def problems(html: str, page: Path | None = None) -> list[str]:
    """What is broken on one page, one line per finding.

    With the page's path, a relative MathJax script is also looked for beside it.
    """
    found = [f"raw role {match.group(0)!r}" for match in RAW_ROLE.finditer(html)]
    for match in REMOTE_ASSET.finditer(html):
        if "stylesheet" in match.group(0) or "<script" in match.group(0).lower():
            found.append(f"loads {match.group(1)} from another site")
    if page is not None and MATH_CONTAINER.search(html):
        script = MATHJAX_SCRIPT.search(html)
        if script is None or not (page.parent / script.group(1)).is_file():
            found.append("has math but its MathJax script is missing from the site")
    prose = CODE.sub("", MATH_CONTAINER.sub("", html))
    found += [f"raw TeX {match.group(0)!r}" for match in RAW_TEX.finditer(prose)]
    for table in RETURNS_TABLE.finditer(html):
        if "<th>Name</th>" not in table.group(1):
            continue
        for cell in FIRST_CELL.finditer(table.group(1)):
            name = re.sub(r"<[^>]+>", "", cell.group(1)).strip()
            if name in PROSE_NAMES:
                found.append(f"Returns table with the name {name!r}")
    return found


def check_site(site: Path) -> dict[str, list[str]]:
    """Problems by page (relative path) of every HTML page under ``site``."""
    if not site.is_dir():
        raise FileNotFoundError(f"{site} is not a built site: run mkdocs build first.")
    report = {}
    for page in sorted(site.rglob("*.html")):
        found = problems(page.read_text(encoding="utf-8"), page)
        if found:
            report[str(page.relative_to(site))] = found
    return report


def main() -> None:
    """Check the site folder given on the command line and exit non-zero on any problem."""
    site = Path(sys.argv[1] if len(sys.argv) > 1 else "site")
    report = check_site(site)
    for page, found in report.items():
        for line in found:
            print(f"{page}: {line}")
    if report:
        sys.exit(f"docs check: {sum(map(len, report.values()))} problems on {len(report)} pages")
    print(f"docs check: {len(list(site.rglob('*.html')))} pages, no problems")


if __name__ == "__main__":
    main()
