import dataclasses
import subprocess
import sys

import pytest

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import DatasetError, OfflineDataset
from anysafe_trl.evaluation import DubinsAvoidSet
from anysafe_trl.world_models import load_world_model
from recipes.dubins import PRESETS, run
from recipes.dubins.__main__ import main


def smoke(tmp_path, **changes):
    return dataclasses.replace(PRESETS["smoke"][1], run_dir=tmp_path, progress=False, **changes)


def test_collect_stage_writes_then_reuses_its_dataset(tmp_path, capsys):
    config = smoke(tmp_path)
    path = run(config)["collect"]
    dataset = OfflineDataset.load(path)
    assert dataset.metadata["episodes_per_split"] == config.collect.episodes()
    written = (path / "metadata.json").stat().st_mtime_ns
    run(config)
    assert "reusing" in capsys.readouterr().out
    assert (path / "metadata.json").stat().st_mtime_ns == written


def test_cached_dataset_of_another_configuration_is_refused(tmp_path):
    run(smoke(tmp_path))
    other = smoke(tmp_path, env=dataclasses.replace(PRESETS["smoke"][1].env, image_size=32))
    with pytest.raises(DatasetError, match="env_params"):
        run(other)
    redone = OfflineDataset.load(run(dataclasses.replace(other, redo=True))["collect"])
    assert redone["train"]["pixels"].shape[-1] == 32


def test_ground_truth_stage_solves_once(tmp_path, capsys):
    config = smoke(tmp_path, stages=("ground_truth",))
    folder = run(config)["ground_truth"]
    [solved] = folder.iterdir()
    written = solved.stat().st_mtime_ns
    run(config)
    assert solved.stat().st_mtime_ns == written
    assert DubinsAvoidSet.load(solved).eps == config.ground_truth.eps
    assert not (tmp_path / "dataset").exists()


def test_presets_scale_up():
    sizes = [PRESETS[name][1].collect.train_episodes for name in ("smoke", "quick", "paper")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
    assert PRESETS["paper"][1].env.image_size == 128


def test_command_line_runs_the_smoke_preset(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "recipes.dubins",
            "smoke",
            "--run-dir",
            str(tmp_path),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "[collect] wrote" in result.stdout and "[ground_truth]" in result.stdout
    assert "[world_model]" in result.stdout
    assert load_world_model(tmp_path / "world_model.pt").config.image_size == 64
    assert "[projector] wrote" in result.stdout and "[calibrate] wrote" in result.stdout
    calibration = CalibrationResult.load(tmp_path / "calibration.pt")
    assert (calibration.alpha, calibration.eps, calibration.num_scores) == (0.1, 0.5, 50)
    assert OfflineDataset.load(tmp_path / "dataset").split_names == [
        "train",
        "val",
        "calibration",
        "test",
    ]


def test_command_line_without_a_preset_runs_quick_with_overrides(tmp_path, capsys):
    main(
        ["--run-dir", str(tmp_path), "--no-progress", "--stages", "ground_truth"]
        + ["--ground-truth.grid.num-xy", "41", "--ground-truth.grid.num-theta", "16"]
    )
    assert "[ground_truth] eps 0.5" in capsys.readouterr().out
    [solved] = (tmp_path / "ground_truth").iterdir()
    assert DubinsAvoidSet.load(solved).grid.num_xy == 41


def test_command_line_reports_a_mismatched_dataset_as_an_error(tmp_path):
    run(smoke(tmp_path, stages=("collect",)))
    with pytest.raises(SystemExit, match="env_params"):
        main(["smoke", "--run-dir", str(tmp_path), "--no-progress", "--env.image-size", "32"])
