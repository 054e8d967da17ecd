"""The point-mass recipe: the third task, written against the shared stages only."""

import dataclasses
import json

from anysafe_trl.data import OfflineDataset
from conftest import SMOKE_THREADS
from recipes.point_mass import PRESETS, RECIPE


def smoke(tmp_path, **changes):
    # The thread count the recorded smoke metrics were measured with: the count changes the
    # last bits, and the default would depend on how busy the machine is.
    changes = {"threads": SMOKE_THREADS, **changes}
    return dataclasses.replace(PRESETS["smoke"][1], run_dir=tmp_path, progress=False, **changes)


def test_smoke_recipe_runs_every_stage_and_reuses_its_artefacts(
    tmp_path, capsys, check_smoke_metrics
):
    config = smoke(tmp_path)
    paths = RECIPE.run(config)
    assert list(paths) == list(RECIPE.stages)
    dataset = OfflineDataset.load(paths["collect"])
    assert dataset["train"]["pixels"].shape[1:] == (3, 32, 32)
    assert dataset["train"].shape[0] == config.episodes[0] * (config.steps + 1)
    metrics = json.loads(paths["evaluate"].with_name("metrics.json").read_text())
    # The always-safe guess calls every grid state safe: the protocol's free baseline.
    assert metrics["always_safe"]["recall"] == 1.0 and metrics["always_safe"]["fpr"] == 1.0
    assert set(metrics) >= {"delta", "filter", "failure_set", "seconds"}
    assert "| filter |" in (tmp_path / "report.md").read_text()
    check_smoke_metrics(metrics, "point_mass")
    capsys.readouterr()
    RECIPE.run(config)
    printed = capsys.readouterr().out
    for stage in ("collect", "projector", "calibrate", "filter", "evaluate"):
        assert f"[{stage}] reusing" in printed


def test_a_changed_setting_remakes_its_stage_and_those_downstream(tmp_path, capsys):
    config = smoke(tmp_path)
    RECIPE.run(config)
    capsys.readouterr()
    RECIPE.run(dataclasses.replace(config, alpha=0.2))
    printed = capsys.readouterr().out
    assert "[projector] reusing" in printed and "[filter] reusing" in printed
    assert "calibration.pt was made from other inputs or settings" in printed
    assert "[evaluate] reusing" not in printed
