"""Test-session set-up shared by the test suite and the doctests."""

import json
import os
from pathlib import Path

import pytest

# MuJoCo picks its OpenGL backend at its first import, which a test module may trigger (through
# torchrl.envs) before anysafe_trl sets its headless default.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def smoke_metrics_match():
    """``match(metrics, recipe)``: whether a smoke run's metrics equal the recorded ones.

    The files in ``tests/data`` hold what the smoke presets measured when they were written
    (timings and the run folder aside), so a refactor that changes a number fails. A change
    meant to change the numbers rewrites them from ``python -m recipes.RECIPE smoke --threads
    2``'s ``metrics.json``, without ``seconds`` and ``run_dir``.
    """

    def match(metrics: dict, recipe: str) -> bool:
        recorded = Path(__file__).parent / "tests" / "data" / f"{recipe}_smoke_metrics.json"
        measured = {k: v for k, v in metrics.items() if k not in ("seconds", "run_dir")}
        return measured == json.loads(recorded.read_text())

    return match
