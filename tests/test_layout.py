"""The task boundary: generic parts never import a task, and moved names keep their old paths."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "anysafe_trl"


def generic_modules():
    return [
        path
        for path in sorted(PACKAGE.rglob("*.py"))
        if "tasks" not in path.relative_to(PACKAGE).parts
    ]


def imported_modules(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module


def test_no_module_outside_tasks_imports_a_task():
    offenders = [
        f"{path.relative_to(PACKAGE.parent)} imports {name}"
        for path in generic_modules()
        for name in imported_modules(path)
        if name == "anysafe_trl.tasks" or name.startswith("anysafe_trl.tasks.")
    ]
    assert generic_modules() and not offenders, offenders


def test_importing_the_generic_packages_loads_no_task():
    packages = ["envs", "data", "evaluation", "modules", "transforms", "objectives", "world_models"]
    code = (
        "import sys\n"
        + "".join(f"import anysafe_trl.{name}\n" for name in packages)
        + "import anysafe_trl.calibration, anysafe_trl.checkpoints, anysafe_trl.training\n"
        + "print(sorted(m for m in sys.modules if m.startswith('anysafe_trl.tasks')))"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert loaded.strip() == "[]"


@pytest.mark.parametrize(
    ("old", "name"),
    [
        ("anysafe_trl.envs", "DubinsCarEnv"),
        ("anysafe_trl.envs", "render_dubins"),
        ("anysafe_trl.data", "collect_dubins_dataset"),
        ("anysafe_trl.evaluation", "EulerAvoidSet"),
        ("anysafe_trl.evaluation", "check_rollouts"),
        ("anysafe_trl.evaluation", "dubins_probe_targets"),
        ("anysafe_trl.modules", "dubins_position_similarity"),
        ("anysafe_trl.envs.franka_sweep", "FrankaSweepEnv"),
        ("anysafe_trl.envs.franka_sweep", "TableRegion"),
        ("anysafe_trl.envs.sweeping", "sweep_toward"),
        ("anysafe_trl.data.franka_sweep", "collect_franka_sweep_dataset"),
    ],
)
def test_moved_names_still_import_from_their_documented_paths(old, name):
    import importlib

    import anysafe_trl.tasks.dubins as dubins
    import anysafe_trl.tasks.franka_sweep as franka_sweep

    task = franka_sweep if "franka" in old or "sweeping" in old else dubins
    assert getattr(importlib.import_module(old), name) is getattr(task, name)


def test_the_franka_sweep_env_is_registered_without_importing_the_task():
    code = (
        "import sys, gymnasium, anysafe_trl.envs\n"
        "spec = gymnasium.spec('anysafe_trl/FrankaSweep-v0')\n"
        "print(spec.entry_point, any(m.startswith('anysafe_trl.tasks') for m in sys.modules))"
    )
    printed = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert printed == ["anysafe_trl.tasks.franka_sweep.env:FrankaSweepEnv", "False"]


def test_an_unknown_name_is_still_an_attribute_error():
    import anysafe_trl.envs

    with pytest.raises(AttributeError, match="has no attribute 'Nowhere'"):
        anysafe_trl.envs.Nowhere  # noqa: B018
