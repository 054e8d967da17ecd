"""The guide docs/guide_own_env.md runs as written, and its filter does what the text says."""

import math
import re
from pathlib import Path

import torch

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide_own_env.md"
PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)


def python_blocks(text):
    """The ```python fenced blocks of a markdown text, in order."""
    return PYTHON_BLOCK.findall(text)


def test_python_blocks_are_found_in_order():
    text = "intro\n```python\na = 1\n```\ntext\n```bash\nls\n```\n```python\nb = a\n```\n"
    assert python_blocks(text) == ["a = 1\n", "b = a\n"]


def test_guide_runs_and_its_filter_helps(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the guide writes its checkpoint to the working directory
    blocks = python_blocks(GUIDE.read_text())
    assert len(blocks) >= 8
    namespace = {"__name__": "guide_own_env"}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the networks are tiny: one thread is as fast, and steadier
    try:
        for index, block in enumerate(blocks):
            exec(compile(block, f"{GUIDE.name} (python block {index + 1})", "exec"), namespace)
    finally:
        torch.set_num_threads(threads)

    assert (tmp_path / "point_mass_filter.pt").is_file()
    # The safety value is lower next to the constraint than far from it.
    near, far = namespace["values"].tolist()
    assert near < far

    # The calibrated threshold is finite and just below the margin at distance eps.
    delta, edge = namespace["calibration"].delta, namespace["margin_at_radius"]
    assert math.isfinite(delta)
    assert 0.8 * edge < delta < edge

    # The filter overrides the unsafe step at the obstacle's edge, and only there.
    probe = namespace["probe"]
    assert namespace["probe_filtered"] == [True, False]
    assert not (probe["action"][0] == probe["task_action"][0]).all()
    assert (probe["action"][1] == probe["task_action"][1]).all()

    # Filtered rollouts are safe far more often, and the fallback did not take over entirely.
    safe_without, safe_with = namespace["safe_without"], namespace["safe_with"]
    assert safe_with > safe_without
    assert safe_with >= 0.9
    assert 0.0 < namespace["filtered_fraction"] < 0.5
    assert namespace["reached_goal"] >= 0.5

    # The hand-written loop ran its updates to finite losses.
    losses = namespace["losses"]
    assert math.isfinite(losses["loss_value"].item())
    assert math.isfinite(losses["loss_actor"].item())
    assert namespace["schedule"].steps_done == 100

    # The switch margin was chosen on validation starts of the guide's own, at each margin.
    choice = namespace["choice"]
    assert [trial.switch_margin for trial in choice.trials] == [0.0, 0.1, 0.2]
    assert all(trial.episodes == 100 for trial in choice.trials)
    assert choice.switch_margin in (None, 0.0, 0.1, 0.2)
