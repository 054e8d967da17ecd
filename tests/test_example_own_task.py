"""examples/own_pixel_task.py: a task written against the installed package alone."""

import ast
import dataclasses
import itertools
import json
from pathlib import Path

import torch

from examples import own_pixel_task as example

EXAMPLE = Path(example.__file__)


def test_the_example_imports_only_the_installed_package_and_its_dependencies():
    tree = ast.parse(EXAMPLE.read_text())
    roots = {
        (alias.name if isinstance(node, ast.Import) else node.module).split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in node.names
    }
    assert roots <= {
        "__future__",
        "functools",
        "dataclasses",
        "pathlib",
        "typing",
        "torch",
        "tensordict",
        "torchrl",
        "anysafe_trl",
    }, roots


def test_braking_is_the_exact_ground_truth():
    # Any sequence of forces that keeps the cart out for 5 steps is beaten by braking, and a
    # braked cart has stopped by then: so braking's verdict is the safe set's.
    generator = torch.Generator().manual_seed(0)
    states = torch.rand(400, 2, generator=generator) * 2 - 1
    centre, eps = torch.tensor(0.1), 0.3
    safe = example.truly_safe(states, centre, eps)
    found = torch.zeros(len(states), dtype=torch.bool)
    for forces in itertools.product((-1.0, -0.5, 0.0, 0.5, 1.0), repeat=5):
        state, out = states, (states[:, 0] - centre).abs() >= eps
        for force in forces:
            state = example.step(state, torch.full((len(states),), force))
            out &= (state[:, 0] - centre).abs() >= eps
        found |= out
    assert not (found & ~safe).any()
    # and the forces on a grid find a way out for every state braking calls safe.
    assert torch.equal(found, safe)
    # Momentum matters: the position alone calls some unsafe states safe.
    assert ((states[:, 0] - centre).abs() >= eps).sum() > safe.sum()
    toward = example.truly_safe(torch.tensor([[0.55, -1.0], [0.55, 0.0]]), centre, eps)
    assert toward.tolist() == [False, True]


def test_the_smoke_preset_runs_every_stage_and_reports_beside_the_guess(tmp_path):
    config = dataclasses.replace(
        example.PRESETS["smoke"][1], run_dir=tmp_path, progress=False, threads=1
    )
    paths = example.RECIPE.run(config)
    assert list(paths) == list(example.RECIPE.stages)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["always_safe"]["recall"] == 1.0 and metrics["always_safe"]["fpr"] == 1.0
    assert metrics["switch_margin"] in (None, *config.switch_margins)
    assert set(metrics["unfiltered"]) >= {"violations", "violations_ci95", "steps_filtered"}
    report = (tmp_path / "report.md").read_text()
    assert "| filter |" in report and "| unfiltered |" in report


def test_every_unfiltered_cart_crosses_its_constraint_from_the_given_starts():
    from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

    config = example.PRESETS["quick"][1]
    model = RSSMWorldModel(
        RSSMConfig(32, stoch_dim=4, deter_dim=8, hidden_dim=8, channels=4, action_dim=1,
                   proprio_dim=0)
    )  # fmt: skip
    episodes = example.CrossingEpisodes(model, None, 0.0, config, seed=1)
    rollout = episodes.rollout(example.drive_right)
    torch.testing.assert_close(rollout["state"][:, 0], episodes.starts["state"])
    assert rollout["latent"].shape == (config.rollout_episodes, config.rollout_steps, 12)
    assert episodes.violated(rollout).all()  # the free baseline: driving right always violates
