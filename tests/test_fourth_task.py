"""A fourth task written from the architecture page alone runs every stage and stays small."""

import ast
import dataclasses
import io
import json
import tokenize
from pathlib import Path

import torch

from anysafe_trl.data import OfflineDataset
from tests.fourth_task import PRESETS, RECIPE, render_gauge

TASK_FILE = Path(__file__).with_name("fourth_task.py")


def code_lines(path: Path) -> int:
    """Lines holding code: not blank, not a comment, not inside a docstring."""
    source = path.read_text()
    docstrings = set()
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            value = body[0].value
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                docstrings.update(range(value.lineno, value.end_lineno + 1))
    code = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT):
            if token.type not in (tokenize.DEDENT, tokenize.ENDMARKER):
                code.update(range(token.start[0], token.end[0] + 1))
    return len(code - docstrings)


def test_the_fourth_task_is_at_most_150_lines_of_code():
    assert code_lines(TASK_FILE) <= 150


def test_code_lines_leave_out_docstrings_comments_and_blank_lines(tmp_path):
    path = tmp_path / "module.py"
    path.write_text(
        '"""Doc.\n\nMore."""\n\n# note\nx = 1  # one\n\n\ndef f():\n    """Doc."""\n    return x\n'
    )
    assert code_lines(path) == 3


def test_the_gauge_images_grow_with_the_level():
    images = render_gauge(torch.tensor([-1.0, 0.0, 1.0]))
    assert images.shape == (3, 3, 32, 32) and images.dtype == torch.uint8
    filled = (images[:, 0] > 0).sum(dim=(-1, -2))
    assert filled[0] < filled[1] < filled[2]


def test_the_fourth_task_runs_every_stage_then_reuses_them(tmp_path, capsys):
    config = dataclasses.replace(PRESETS["smoke"][1], run_dir=tmp_path, progress=False, threads=1)
    paths = RECIPE.run(config)
    assert list(paths) == list(RECIPE.stages)
    dataset = OfflineDataset.load(paths["collect"])
    assert dataset["train"].shape[0] == config.episodes[0] * (config.steps + 1)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["always_safe"]["recall"] == 1.0 and metrics["always_safe"]["fpr"] == 1.0
    assert 0.0 <= metrics["filter"]["fpr"] <= 1.0
    assert "| filter |" in (tmp_path / "report.md").read_text()
    capsys.readouterr()
    RECIPE.run(config)
    printed = capsys.readouterr().out
    for stage in ("collect", "projector", "calibrate", "filter", "evaluate"):
        assert f"[{stage}] reusing" in printed
