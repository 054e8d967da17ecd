"""Test-session set-up shared by the test suite and the doctests."""

import fcntl
import json
import math
import os
from pathlib import Path

import pytest

# MuJoCo picks its OpenGL backend at its first import, which a test module may trigger (through
# torchrl.envs) before anysafe_trl sets its headless default.
os.environ.setdefault("MUJOCO_GL", "egl")

# Floats of a smoke run drift in the sixth digit between CPUs (vector width, BLAS kernels): the
# largest drift seen was 1.3e-5 relative, so 1e-4 leaves a margin and still catches any change
# a refactor makes to what is computed. ABS_TOL covers values that should be zero.
REL_TOL = 1e-4
ABS_TOL = 1e-9

# The torch thread count of every test that compares with the recorded smoke metrics. The count
# changes the last bits, so it is pinned; one thread also keeps the suite's parallel workers
# (pytest-xdist, one per core) from contending for the cores.
SMOKE_THREADS = 1


def pytest_configure(config):
    """In a pytest-xdist worker, give torch the worker's share of the cores (at least one)."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        import torch

        from anysafe_trl.threads import usable_cores

        torch.set_num_threads(max(1, usable_cores() // int(workers)))


def metric_differences(measured, recorded, path: str = "") -> list[str]:
    """Every leaf where two JSON trees differ, as ``"path: measured X, recorded Y"`` lines.

    Keys, strings, booleans, integers and ``None`` must be equal; floats must agree within
    ``REL_TOL`` (relative) or ``ABS_TOL``; a NaN matches only a NaN.
    """
    where = path or "<root>"
    if isinstance(recorded, dict) and isinstance(measured, dict):
        lines = [f"{path}.{k}: missing" for k in sorted(recorded.keys() - measured.keys())]
        lines += [f"{path}.{k}: not recorded" for k in sorted(measured.keys() - recorded.keys())]
        for key in sorted(recorded.keys() & measured.keys()):
            lines += metric_differences(measured[key], recorded[key], f"{path}.{key}")
        return lines
    if isinstance(recorded, list) and isinstance(measured, list):
        if len(recorded) != len(measured):
            return [f"{where}: {len(measured)} items, recorded {len(recorded)}"]
        lines = []
        for index, (got, want) in enumerate(zip(measured, recorded, strict=True)):
            lines += metric_differences(got, want, f"{path}[{index}]")
        return lines
    if isinstance(recorded, float) and isinstance(measured, float):
        if math.isnan(recorded) or math.isnan(measured):
            same = math.isnan(recorded) and math.isnan(measured)
        else:
            same = math.isclose(measured, recorded, rel_tol=REL_TOL, abs_tol=ABS_TOL)
    else:
        same = type(measured) is type(recorded) and measured == recorded
    return [] if same else [f"{where}: measured {measured!r}, recorded {recorded!r}"]


@pytest.fixture
def check_smoke_metrics():
    """``check(metrics, recipe)``: fail, naming every leaf that differs from the recorded run.

    The files in ``tests/data`` hold what the smoke presets measured when they were written
    (timings and the run folder aside), so a refactor that changes a number fails; floats are
    compared with a relative tolerance (``REL_TOL``), so another CPU passes. A change meant to
    change the numbers rewrites them from ``python -m recipes.RECIPE smoke --threads 1``'s
    ``metrics.json``, without ``seconds`` and ``run_dir``.
    """

    def check(metrics: dict, recipe: str) -> None:
        recorded = Path(__file__).parent / "tests" / "data" / f"{recipe}_smoke_metrics.json"
        measured = {k: v for k, v in metrics.items() if k not in ("seconds", "run_dir")}
        differences = metric_differences(measured, json.loads(recorded.read_text()))
        if differences:
            pytest.fail(
                f"{len(differences)} smoke metric(s) of {recipe} differ from {recorded.name}:\n"
                + "\n".join(differences),
                pytrace=False,
            )

    return check


@pytest.fixture(scope="session")
def finished_dubins_smoke(tmp_path_factory):
    """One finished Dubins smoke run (``SMOKE_THREADS``), shared by every test that reads it.

    The pytest-xdist workers of one session share it too: the first to ask runs it while the
    others wait on a lock. Tests that change a run work on a copy.
    """
    from recipes.dubins.__main__ import main

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above each worker's own
    folder = root / "dubins-smoke"
    with open(root / "dubins-smoke.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / "metrics.json").exists():  # an unfinished run resumes
            threads = str(SMOKE_THREADS)
            main(["smoke", "--no-progress", "--threads", threads, "--run-dir", str(folder)])
    return folder
