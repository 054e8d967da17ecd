"""The architecture page's stage graph is the one the stage declarations give."""

import importlib.util
from pathlib import Path

import pytest

from anysafe_trl.pipeline import Recipe, StageSpec

ROOT = Path(__file__).resolve().parents[1]


def load_generator():
    spec = importlib.util.spec_from_file_location("stage_graph", ROOT / "docs" / "stage_graph.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_architecture_page_shows_the_declared_stage_graph():
    graph = load_generator()
    on_page = graph.page_block(graph.PAGE.read_text())
    assert on_page == graph.generated(), "run `python docs/stage_graph.py` and commit the page"


def test_a_changed_declaration_changes_the_generated_graph():
    graph = load_generator()
    made = lambda config, run, record: record.artefacts[0]  # noqa: E731
    plain = graph.recipe_table("demo", Recipe(None))
    own = StageSpec("scenes", made, "scenes/", read_by=("projector",))
    with_scenes = graph.recipe_table("demo", Recipe(None, [own]))
    assert with_scenes != plain
    assert "| scenes | - | `scenes/` | projector |" in with_scenes
    projector = next(line for line in with_scenes if line.startswith("| projector |"))
    assert "collect, world_model, scenes" in projector


def test_declarations_that_do_not_form_a_graph_are_refused():
    made = lambda config, run, record: record.artefacts[0]  # noqa: E731
    with pytest.raises(ValueError, match="unknown stage 'evalute'"):
        Recipe(None, [StageSpec("scenes", made, "scenes/", read_by=("evalute",))])
    with pytest.raises(ValueError, match="reads unknown stages"):
        Recipe(None, [StageSpec("scenes", made, "scenes/", reads=("dataset",))])
    with pytest.raises(ValueError, match="unique"):
        Recipe(None, [StageSpec("filter", made, "filters/")])
    cycle = [
        StageSpec("a", made, "a", reads=("b",)),
        StageSpec("b", made, "b", reads=("a",)),
    ]
    with pytest.raises(ValueError, match="cycle"):
        Recipe(None, cycle)


def test_a_stage_runs_after_every_stage_it_reads():
    made = lambda config, run, record: record.artefacts[0]  # noqa: E731
    late = StageSpec("classifier", made, "classifier.pt", reads=("world_model",))
    stages = list(Recipe(None, [late]).stages)
    assert stages.index("classifier") == stages.index("world_model") + 1
