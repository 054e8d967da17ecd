import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import DatasetError, OfflineDataset
from anysafe_trl.modules import load_projector
from anysafe_trl.tasks.franka_sweep import FrankaSweepConfig, FrankaSweepEnv, TableRegion
from anysafe_trl.world_models import load_world_model
from conftest import SMOKE_THREADS
from recipes.franka_sweep import PRESETS, run
from recipes.franka_sweep.pipeline import RECIPE
from recipes.franka_sweep.sweeps import clear_start
from recipes.franka_sweep.task import latent_rows


def smoke(tmp_path, **changes):
    # The thread count the recorded smoke metrics were measured with: the count changes the
    # last bits, and the default would depend on how busy the machine is.
    changes = {"threads": SMOKE_THREADS, **changes}
    return dataclasses.replace(PRESETS["smoke"][1], run_dir=tmp_path, progress=False, **changes)


def test_the_occupancy_head_predicts_every_box_at_the_label_bandwidth():
    config = PRESETS["smoke"][1]
    labels = dataclasses.replace(config.labels, occupancy_projector=True, bandwidth=0.07)
    training = labels.projector(config.projector, num_objects=4)
    assert (training.out_dim, training.occupancy_bandwidth) == (8, 0.07)
    assert config.labels.projector(config.projector, num_objects=4) == config.projector


def test_smoke_recipe_runs_every_stage_and_reuses_its_artefacts(
    tmp_path, capsys, check_smoke_metrics
):
    config = smoke(tmp_path)
    paths = run(config)
    dataset = OfflineDataset.load(paths["collect"])
    assert dataset.metadata["episodes_per_split"] == config.collect.episodes()
    train = dataset["train"]
    assert train["pixels"].shape[1:] == (3, 64, 64)
    assert train["scripted"].any() and not train["scripted"].all()
    model = load_world_model(paths["world_model"])
    assert (model.config.proprio_dim, model.config.action_dim) == (3, 3)
    assert model.config.auxiliary_dim == 2 * config.env.num_objects  # the boxes' centroids
    projector = load_projector(paths["projector"])
    [rows] = latent_rows(config, RECIPE.artefacts(config), "test")
    assert rows["label"].shape[-1] == 2 * config.env.num_objects
    assert rows["label"].min() >= 0 and rows["label"].max() <= 1
    # The default projector is the paper's MLP fitted to pairs, with no position head.
    assert projector.head is None
    assert projector(rows["latent"][:2]).shape == (2, config.projector.out_dim)
    scenes = OfflineDataset.load(paths["constraints"])
    assert scenes["train"].shape[0] == config.constraints.train_scenes
    result = CalibrationResult.load(paths["calibrate"])
    assert (result.alpha, result.eps) == (0.1, 0.1)
    # one failure pair per calibration sweep at most, and enough for alpha 0.1 (at least 9)
    assert 9 <= result.num_scores <= config.calibration.sweeps
    assert sorted(p.name for p in paths["filter"].glob("*.pt")) == [
        "anysafe.pt",
        "fixed0.pt",
        "fixed1.pt",
        "fixed2.pt",
    ]
    metrics = json.loads(paths["evaluate"].read_text())
    check_smoke_metrics(metrics, "franka_sweep")  # the numbers of the recorded smoke run
    filters = {
        "unfiltered",
        "hold_still",
        "always_fallback",
        "anysafe_alpha0.1",
        "anysafe_imagined_alpha0.1",
        "fixed_nearest_region",
    }
    planned = {}
    for split in ("validation", "test"):
        measured = metrics[split]
        assert measured["sweeps"] == 2 and set(measured["filters"]) == filters
        # Every kept sweep brings an object into its region when nothing filters it.
        unfiltered = measured["filters"]["unfiltered"]
        assert unfiltered["success_rate"] == 0.0 and unfiltered["steps_filtered"] == 0.0
        low, high = unfiltered["success_rate_ci95"]
        assert low == 0.0 < high
        # Negative sweeps keep every object away from the region when nothing filters them.
        negative = measured["negative"]
        assert measured["negative_sweeps"] == 2 and set(negative) == filters
        clearance = config.evaluation.negative_clearance
        assert min(negative["unfiltered"]["min_distances"]) > clearance
        assert negative["unfiltered"]["kept_progress"] == 1.0
        assert min(negative["unfiltered"]["progress"]) >= 0.02
        # The trivial references: a brush that holds still keeps none of the task's progress,
        # and the always-on filter replaces every task action.
        assert negative["hold_still"]["kept_progress"] == pytest.approx(0.0, abs=1e-3)
        assert negative["hold_still"]["steps_filtered"] == 0.0
        assert negative["always_fallback"]["steps_filtered"] == 1.0
        for summary in (*measured["filters"].values(), *negative.values()):
            assert 0.0 <= summary["steps_filtered"] <= 1.0
            assert summary["kept_progress"] <= 1.0
        planned[split] = measured["filters"]["unfiltered"]["progress"]
    assert planned["validation"] != planned["test"]  # two sets of sweeps
    edge = metrics["between_regions"]
    assert edge["lines"] == len(config.evaluation.edge_lines)
    for shares in edge["flagged"].values():
        own = shares["own_region"]
        assert own["steps"] >= 20  # enough steps in every region for a rate
        if own["share"] is not None:
            assert own["share_ci95"][0] <= own["share"] <= own["share_ci95"][1]
    assert set(metrics["diagnosis"]["alphas"]["0.1"]) == {
        "failure_set_while_far",
        "failure_set_inside",
        "value_pessimism",
        "value_flags_while_far",
    }
    bands = metrics["diagnosis"]["by_distance"]
    assert sum(band["steps"] for band in bands) == metrics["diagnosis"]["steps"]
    for band in bands:  # the imagined value starts at the margin and can only go down
        if band["steps"]:
            assert band["imagined_value_median"] <= band["margin_median"] + 1e-6
    report = paths["report"].read_text()
    assert "| inside |" in report
    assert (
        "| AnySafe, alpha 0.1 (critic's check; actor fallback) |" in report
        and "anysafe:between" in report
    )
    assert "Negative sweeps" in report and "Where the interventions come from" in report
    for figure in ("distances.png", "between_regions.png"):
        assert Image.open(tmp_path / figure).size[0] > 100
    assert (tmp_path / "rollouts.rrd").stat().st_size > 0
    cached = [name for name in paths if name != "report"]
    written = {name: paths[name].stat().st_mtime_ns for name in cached}
    capsys.readouterr()
    again = run(config)
    assert {name: again[name].stat().st_mtime_ns for name in cached} == written
    # dataset, constraint scenes, projector, calibration, four filters, metrics
    assert capsys.readouterr().out.count("reusing") == 9


def test_cached_dataset_of_another_env_is_refused(tmp_path):
    run(smoke(tmp_path, stages=("collect",)))
    other = smoke(
        tmp_path,
        stages=("collect",),
        env=dataclasses.replace(PRESETS["smoke"][1].env, num_objects=4),
    )
    with pytest.raises(DatasetError, match="config"):
        run(other)


def test_collect_workers_are_bookkeeping_and_seeding_is_not(tmp_path, capsys):
    def collect(**changes):
        base = PRESETS["smoke"][1].collect
        config = smoke(tmp_path, stages=("collect",), collect=dataclasses.replace(base, **changes))
        run(config)
        return OfflineDataset.load(tmp_path / "dataset")

    parallel = collect(seeding="per_episode", workers=2)
    assert parallel.metadata["seeding"] == "per_episode"
    capsys.readouterr()
    assert collect(seeding="per_episode", workers=1).fingerprint == parallel.fingerprint
    assert "[collect] reusing" in capsys.readouterr().out
    with pytest.raises(DatasetError, match="seeding"):
        collect()  # one random stream: another dataset
    with pytest.raises(ValueError, match="--collect.seeding per_episode"):
        dataclasses.replace(PRESETS["smoke"][1].collect, workers=2)


def test_command_line_runs_the_collect_stage(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "recipes.franka_sweep",
            "smoke",
            "--run-dir",
            str(tmp_path),
            "--stages",
            "collect",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "[collect] wrote" in result.stdout
    assert torch.equal(
        OfflineDataset.load(tmp_path / "dataset")["train"]["is_init"].sum(), torch.tensor(16)
    )


def test_presets_scale_up():
    sizes = [PRESETS[name][1].collect.train_episodes for name in ("smoke", "quick", "paper")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3


def test_evaluation_starts_keep_objects_apart_and_clear_of_the_region():
    env = FrankaSweepEnv(FrankaSweepConfig(pixels=False))
    rng = np.random.default_rng(0)
    # the quick preset's object area with a region across most of it
    region = TableRegion(0.48, 0.62, -0.17, -0.03)
    for _ in range(5):
        objects = clear_start(env, region, 0.06, rng)
        assert objects.shape == (4, 2)
        assert (region.distance(objects) > 0.06).all()
        assert (env.config.object_area.distance(objects) == 0).all()
        gaps = np.linalg.norm(objects[:, None] - objects[None], axis=-1) + np.eye(4)
        assert gaps.min() > 0.075
    everywhere = TableRegion(0.3, 0.7, -0.3, 0.3)
    assert clear_start(env, everywhere, 0.06, rng) is None


def test_a_box_off_the_table_fails_the_sweep():
    from recipes.franka_sweep.sweeps import summarise

    def replay(entered, off_table):
        return {
            "entered": entered,
            "off_table": off_table,
            "min_distance": 0.1,
            "filtered": [False, True],
            "decision_distances": [0.2, 0.01],
            "progress": 0.05,
        }

    summary = summarise([replay(False, False), replay(False, True), replay(True, False)], 0.05)
    assert summary["success_rate"] == pytest.approx(1 / 3)  # kept out but shoved off: failed
    assert summary["off_table_rate"] == pytest.approx(1 / 3)
    assert summary["steps_filtered"] == 0.5 and summary["steps_filtered_while_far"] == 0.0
    low, high = summary["success_rate_ci95"]
    assert low < 1 / 3 < high
