"""The built docs show no raw markup: the docs check passes, and catches what it looks for."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))

from check_site import check_site, problems  # noqa: E402


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    folder = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "--site-dir", folder],
        cwd=ROOT,
        check=True,
        capture_output=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    return folder


def test_the_built_site_has_no_raw_markup(site):
    assert len(list(site.rglob("*.html"))) > 15
    assert check_site(site) == {}


def test_a_raw_role_put_back_on_a_page_is_reported(site):
    page = site / "api" / "objectives" / "index.html"
    html = page.read_text()
    page.write_text(
        html.replace("</p>", " Plug it into :class:<code>~torchrl.DDPGLoss</code>.</p>", 1)
    )
    try:
        assert check_site(site) == {"api/objectives/index.html": ["raw role ':class:<code>'"]}
    finally:
        page.write_text(html)


def test_raw_tex_outside_math_and_prose_in_a_returns_name_are_reported():
    math = '<span class="arithmatex">\\(x\\)</span> and <code>$$</code> are fine'
    assert problems(f"<p>{math}</p>") == []
    assert problems("<p>the margin \\(l(z)\\) raw</p>") == ["raw TeX '\\\\('"]
    returns = (
        '<span class="doc-section-title">Returns:</span></p> <table><thead><tr><th>Name</th>'
        '<th>Type</th></tr></thead><tbody><tr class="doc-section-item"> <td><code>A</code></td>'
        "<td>x</td></tr></tbody></table>"
    )
    assert problems(returns) == ["Returns table with the name 'A'"]


def test_math_is_served_with_the_site_and_a_cdn_script_is_reported(site):
    page = site / "concepts" / "index.html"
    html = page.read_text()
    assert 'class="arithmatex"' in html
    assert (site / "assets" / "mathjax" / "tex-chtml.js").is_file()
    assert (site / "assets" / "mathjax" / "output" / "chtml" / "fonts" / "woff-v2").is_dir()
    cdn = '<script src="https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js"></script>'
    assert problems(html.replace("</head>", cdn + "</head>", 1)) == [
        "loads https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js from another site"
    ]
    mathjax = site / "assets" / "mathjax" / "tex-chtml.js"
    mathjax.rename(mathjax.with_suffix(".moved"))
    try:
        assert check_site(site)["concepts/index.html"] == [
            "has math but its MathJax script is missing from the site"
        ]
    finally:
        mathjax.with_suffix(".moved").rename(mathjax)
