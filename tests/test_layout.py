"""The task boundary: generic parts never import a task, and task names have one import path."""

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


def test_the_package_imports_nothing_from_the_repository_around_it():
    # The wheel ships anysafe_trl alone: recipes, benchmarks, examples and tests stay behind.
    outside = ("recipes", "benchmarks", "examples", "tests")
    offenders = [
        f"{path.relative_to(PACKAGE.parent)} imports {name}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for name in imported_modules(path)
        if name.split(".")[0] in outside
    ]
    assert not offenders, offenders


def test_importing_the_generic_packages_loads_no_task():
    packages = [
        "envs",
        "data",
        "evaluation",
        "modules",
        "transforms",
        "objectives",
        "world_models",
        "pipeline",
    ]
    code = (
        "import sys\n"
        + "".join(f"import anysafe_trl.{name}\n" for name in packages)
        + "import anysafe_trl.calibration, anysafe_trl.checkpoints\n"
        + "import anysafe_trl.resumable_training\n"
        + "print(sorted(m for m in sys.modules if m.startswith('anysafe_trl.tasks')))"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert loaded.strip() == "[]"


@pytest.mark.parametrize(
    "statement",
    [
        "from anysafe_trl.envs import DubinsCarEnv",
        "from anysafe_trl.data import collect_dubins_dataset",
        "from anysafe_trl.evaluation import EulerAvoidSet",
        "from anysafe_trl.modules import dubins_position_similarity",
        "import anysafe_trl.envs.franka_sweep",
        "import anysafe_trl.envs.sweeping",
        "import anysafe_trl.data.franka_sweep",
    ],
)
def test_the_old_import_paths_are_gone(statement):
    assert not (PACKAGE / "_moved.py").exists()
    with pytest.raises(ImportError):
        exec(statement, {})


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


RECIPES = PACKAGE.parent / "recipes"
# The modules every recipe has, one job each; a recipe adds modules of its own beside them.
RECIPE_LAYOUT = {
    "__init__.py",  # the presets, the configuration class, RECIPE, STAGES and run
    "__main__.py",  # the command line
    "config.py",  # the configuration dataclasses and PRESETS
    "task.py",  # the Task subclass and the recipe's own stages
    "pipeline.py",  # RECIPE: the shared stages bound to the task
    "evaluate.py",  # the evaluation protocol
    "report.py",  # the report's lines and figures
}


def recipe_packages():
    return sorted(path.parent for path in RECIPES.glob("*/__init__.py"))


def test_every_recipe_has_the_same_layout():
    assert [package.name for package in recipe_packages()] == [
        "dubins",
        "franka_sweep",
        "point_mass",
    ]
    for package in recipe_packages():
        modules = {path.name for path in package.glob("*.py")}
        assert RECIPE_LAYOUT <= modules, f"{package.name} lacks {RECIPE_LAYOUT - modules}"


def test_no_task_module_opens_a_run_folder_path_itself():
    # The stages hand a task the RunArtefacts of its run; only the run's own ``run_dir``
    # (``run.run_dir``) may be read, and only the configuration declares the field.
    modules = [
        path
        for package in recipe_packages()
        for path in package.glob("*.py")
        if path.name != "config.py"
    ]
    modules.append(PACKAGE.parent / "examples" / "own_pixel_task.py")
    opened = []
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "run_dir":
                owner = node.value
                if not (isinstance(owner, ast.Name) and owner.id == "run"):
                    opened.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}")
    assert not opened, f"run-folder paths opened outside RunArtefacts: {opened}"
