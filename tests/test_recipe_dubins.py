import dataclasses
import json
import re
import shutil
import subprocess
import sys

import pytest
import torch
from PIL import Image
from torchrl.envs import TransformedEnv

from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import DatasetError, OfflineDataset
from anysafe_trl.modules import CriticRefinedActor, ImaginedFallbackValue, latent_safety_filter
from anysafe_trl.tasks.dubins import DubinsAvoidSet, DubinsCarEnv
from anysafe_trl.world_models import load_world_model
from conftest import SMOKE_THREADS
from recipes.dubins import PRESETS, RECIPE, run
from recipes.dubins.__main__ import main


def smoke(tmp_path, **changes):
    # The thread count the recorded smoke metrics were measured with: the count changes the
    # last bits, and the default would depend on how busy the machine is.
    changes = {"threads": SMOKE_THREADS, **changes}
    return dataclasses.replace(PRESETS["smoke"][1], run_dir=tmp_path, progress=False, **changes)


def test_collect_stage_writes_then_reuses_its_dataset(tmp_path, capsys):
    config = smoke(tmp_path, stages=("collect",))
    path = run(config)["collect"]
    dataset = OfflineDataset.load(path)
    assert dataset.metadata["episodes_per_split"] == config.collect.episodes()
    written = (path / "metadata.json").stat().st_mtime_ns
    run(config)
    assert "reusing" in capsys.readouterr().out
    assert (path / "metadata.json").stat().st_mtime_ns == written


def test_cached_dataset_of_another_configuration_is_refused(tmp_path):
    run(smoke(tmp_path, stages=("collect",)))
    other = smoke(
        tmp_path,
        stages=("collect",),
        env=dataclasses.replace(PRESETS["smoke"][1].env, image_size=32),
    )
    with pytest.raises(DatasetError, match="env_params"):
        run(other)
    redone = OfflineDataset.load(run(dataclasses.replace(other, redo=True))["collect"])
    assert redone["train"]["pixels"].shape[-1] == 32


def test_ground_truth_stage_solves_once(tmp_path, capsys):
    config = smoke(tmp_path, stages=("ground_truth",))
    folder = run(config)["ground_truth"]
    solved = sorted(folder.iterdir())
    written = [path.stat().st_mtime_ns for path in solved]
    run(config)
    assert [path.stat().st_mtime_ns for path in solved] == written
    assert sorted(DubinsAvoidSet.load(path).eps for path in solved) == [0.3, 0.4, 0.5]
    assert not (tmp_path / "dataset").exists()


def test_presets_scale_up():
    sizes = [PRESETS[name][1].collect.train_episodes for name in ("smoke", "quick", "paper")]
    assert sizes == sorted(sizes) and len(set(sizes)) == 3
    assert PRESETS["paper"][1].env.image_size == 128


def test_command_line_runs_the_smoke_preset(tmp_path, check_smoke_metrics, finished_dubins_smoke):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "recipes.dubins",
            "smoke",
            "--run-dir",
            str(tmp_path),
            "--no-progress",
            "--threads",
            str(SMOKE_THREADS),  # as the recorded smoke metrics were measured
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert f"[run] torch uses {SMOKE_THREADS} thread(s)" in result.stdout
    assert re.search(r"\[run\] done in \d+ s \(collect \d+ s, ground_truth \d+ s, ", result.stdout)
    assert "[collect] wrote" in result.stdout and "[ground_truth]" in result.stdout
    assert "[world_model]" in result.stdout
    assert load_world_model(tmp_path / "world_model.pt").config.image_size == 64
    assert "[projector] wrote" in result.stdout and "[calibrate] wrote" in result.stdout
    calibration = CalibrationResult.load(tmp_path / "calibration.pt")
    assert (calibration.alpha, calibration.eps, calibration.num_scores) == (0.1, 0.5, 20)
    assert OfflineDataset.load(tmp_path / "dataset").split_names == [
        "train",
        "val",
        "calibration",
        "test",
    ]
    assert "[filter] anysafe trained" in result.stdout and "[report] wrote" in result.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    check_smoke_metrics(metrics, "dubins")  # the numbers of the recorded smoke run
    for split in ("validation", "test"):
        measured_set = metrics[split]
        anysafe = measured_set["variants"]["anysafe"]
        assert 0 <= anysafe["safe_rate"] <= 1 and anysafe["num_rollouts"] == 6
        low, high = anysafe["safe_rate_ci95"]
        assert low <= anysafe["safe_rate"] <= high
        assert anysafe["fallback"] == "refined (9 candidates)"
        assert measured_set["actor_fallback"]["fallback"] == "actor (paper)"
        # the deployed fallback's value is the critic's best over the actor and the candidates,
        # so it calls at least as many states safe as the actor's value
        deployed = anysafe["deployed_grid"]
        assert deployed["recall"] >= anysafe["recall"] and deployed["fpr"] >= anysafe["fpr"]
        assert sorted(measured_set["calibration"]) == ["0.3", "0.4", "0.5"]
        for radius, measured in measured_set["calibration"].items():
            assert 0 <= measured["set_recall"] <= 1 and measured["set_recall_pairs"] > 0
            assert measured["coverage_target"] == pytest.approx(1 - 0.1)  # the smoke's alpha
            assert measured["overshoot"] == pytest.approx(
                measured["mean_min_distance"] - float(radius)
            )
        assert sorted(measured_set["references"]) == ["hard_left", "straight"]
        oracle = measured_set["oracle"]
        assert oracle["safe_rate"] == 1.0  # the exact value keeps every safe start safe
        assert measured_set["hard_starts"]["oracle"]["safe_rate"] == 1.0
        for values in (
            anysafe,
            oracle,
            measured_set["no_filter"],
            *measured_set["references"].values(),
        ):
            assert 0 <= values["left_arena"] <= values["safe_rate"] + 1e-6  # only safe ones leave
        for values in (anysafe, oracle, *measured_set["references"].values()):
            if values["rescue_rate"] is not None:
                assert 0 <= values["rescue_in_arena"] <= values["rescue_rate"] <= 1
    report = (tmp_path / "report.md").read_text()
    assert "AnySafe (Z x Z), fallback actor (paper: distance label" in report
    assert "| 0.082 |" in report and "Table III" in report
    assert report.index("# Test set") < report.index("# Validation set")
    assert "What the protocol gives for free" in report and "| straight (no filter) |" in report
    assert "| ground-truth oracle (least restrictive, exact value) |" in report
    for name in metrics["figures"]:
        assert name in report
        with Image.open(tmp_path / name) as image:
            assert image.format == "PNG" and min(image.size) > 100
    assert (tmp_path / "rollouts.rrd").stat().st_size > 1000
    assert json.loads((tmp_path / "config.json").read_text())["filter"]["variants"] == ["anysafe"]
    # a filter from the saved run in a few lines: a constraint image in, a filtered policy out
    env = DubinsCarEnv(num_envs=3, seed=0)
    constraint = env.reset()[0].select("pixels", "proprio")
    tracker, shield = latent_safety_filter(
        lambda td: td.set("action", torch.zeros(3, 1)),
        constraint,
        world_model=tmp_path / "world_model.pt",
        networks=tmp_path / "filters" / "anysafe.pt",
        calibration=tmp_path / "calibration.pt",
    )
    rollout = TransformedEnv(env, tracker).rollout(4, shield)
    assert rollout["filtered"].dtype == torch.bool and rollout["action"].shape == (3, 4, 1)
    # the same seed gives the same numbers, in a fresh process and in this one (after others)
    repeat = json.loads((finished_dubins_smoke / "metrics.json").read_text())
    for result_ in (metrics, repeat):
        result_.pop("seconds"), result_.pop("run_dir")
    assert repeat == metrics


def test_a_changed_input_remakes_what_depends_on_it(tmp_path, capsys):
    stages = ("collect", "world_model", "projector", "calibrate", "filter")
    config = smoke(tmp_path, stages=stages)
    run(config)
    capsys.readouterr()
    run(config)
    out = capsys.readouterr().out
    assert "[projector] reusing" in out and "[filter] reusing" in out
    changed = dataclasses.replace(config, projector=dataclasses.replace(config.projector, steps=7))
    run(changed)
    out = capsys.readouterr().out
    assert "projector.pt was made from other inputs or settings" in out
    assert "calibration.pt was made from other inputs" in out
    assert "[filter] anysafe trained" in out
    # Saving and logging intervals change nothing that a stage makes.
    training = dataclasses.replace(changed.filter.training, checkpoint_every=20, log_every=2)
    relogged = dataclasses.replace(
        changed, filter=dataclasses.replace(changed.filter, training=training)
    )
    run(relogged)
    assert "[filter] reusing" in capsys.readouterr().out
    # A missing per-radius threshold, or another main radius, remakes the calibration.
    (tmp_path / "calibration-eps0.3.pt").unlink()
    run(relogged)
    out = capsys.readouterr().out
    assert "[calibrate] wrote" in out and (tmp_path / "calibration-eps0.3.pt").exists()
    other_eps = dataclasses.replace(
        relogged, ground_truth=dataclasses.replace(relogged.ground_truth, eps=0.4)
    )
    run(other_eps)
    out = capsys.readouterr().out
    assert "[calibrate] wrote" in out
    assert "[filter] anysafe trained" in out
    assert CalibrationResult.load(tmp_path / "calibration.pt").eps == 0.4


def test_command_line_without_a_preset_runs_quick_with_overrides(tmp_path, capsys):
    main(
        ["--run-dir", str(tmp_path), "--no-progress", "--stages", "ground_truth"]
        + ["--ground-truth.grid.num-xy", "41", "--ground-truth.grid.num-theta", "16"]
    )
    assert "[ground_truth] eps 0.5" in capsys.readouterr().out
    solved = [DubinsAvoidSet.load(path) for path in (tmp_path / "ground_truth").iterdir()]
    assert sorted(truth.eps for truth in solved) == [0.3, 0.4, 0.5]
    assert all(truth.grid.num_xy == 41 for truth in solved)


def test_command_line_reports_a_mismatched_dataset_as_an_error(tmp_path):
    run(smoke(tmp_path, stages=("collect",)))
    with pytest.raises(SystemExit, match="env_params"):
        main(["smoke", "--run-dir", str(tmp_path), "--no-progress", "--env.image-size", "32"])


def test_every_filter_variant_trains_and_is_reported(finished_dubins_smoke, tmp_path, capsys):
    shutil.copytree(finished_dubins_smoke, tmp_path, dirs_exist_ok=True)  # the shared stages
    config = smoke(tmp_path)
    config = dataclasses.replace(
        config, filter=dataclasses.replace(config.filter, variants=("all",))
    )
    capsys.readouterr()
    run(config)
    # the other variants, Latent-Fix's classifier among their inputs, retrain no AnySafe filter
    assert f"[filter] reusing {tmp_path / 'filters' / 'anysafe.pt'}" in capsys.readouterr().out
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["test"]["variants"]) == set(config.filter.selected())
    assert set(metrics["validation"]["variants"]) == set(config.filter.selected())
    assert len(config.filter.selected()) == 9
    report = (tmp_path / "report.md").read_text()
    for name in (
        "Privileged-Fix",
        "Latent-Fix, fallback refined (9 candidates) (ours)",
        "Z~ x Z~, fallback refined (9 candidates) (ours)",
        "Z x P (9 prototypes)",
    ):
        assert name in report


def test_failure_set_recall_counts_the_similar_grid_pairs_inside_the_set():
    from recipes.dubins.context import EvaluationContext
    from recipes.dubins.evaluate import failure_set_recall

    grid = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.45, 0.0, 1.0], [0.9, 0.0, 0.0]])
    context = EvaluationContext(
        world_model=None,
        centres=torch.zeros(2, 2),
        constraint_latents=torch.zeros(2, 2),
        fixed_latent=torch.zeros(2),
        grid_states=grid,
        grid_latents=grid[:, :2],  # the "latent" is the position
        truths={},
        thresholds={0.5: 0.2},
    )

    def distance_margin(latent, constraint):  # inside the set when within 0.2 of the constraint
        return (latent - constraint).norm(dim=-1, keepdim=True)

    # Three grid states lie within 0.5 of each constraint; only the one at it has margin <= 0.2.
    measured = failure_set_recall(distance_margin, context, 0.5)
    assert measured == {"set_recall": 1 / 3, "set_recall_pairs": 6}


def test_the_filter_page_snippet_runs_as_shown_on_a_saved_run(finished_dubins_smoke):
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "filters.md").read_text()
    critic_check, refined_fallback, imagined_check = [
        block.replace("runs/dubins-quick", str(finished_dubins_smoke))
        for block in re.findall(r"```python\n(.*?)```", page, re.DOTALL)
        if "latent_safety_filter(" in block
    ]
    namespace = {}
    exec(critic_check, namespace)
    rollout = namespace["rollout"]
    assert rollout["filtered"].dtype == torch.bool and rollout.batch_size[0] == 4
    exec(refined_fallback, namespace)  # continues the first snippet
    assert isinstance(namespace["shield"].actor, CriticRefinedActor)
    assert namespace["rollout"]["filtered"].dtype == torch.bool
    exec(imagined_check, namespace)  # likewise
    assert isinstance(namespace["shield"].critic, ImaginedFallbackValue)
    assert namespace["rollout"]["filtered"].dtype == torch.bool


def test_the_filter_page_export_snippet_runs_the_program_it_writes(
    finished_dubins_smoke, tmp_path, monkeypatch
):
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "filters.md").read_text()
    blocks = [
        block.replace("runs/dubins-quick", str(finished_dubins_smoke))
        for block in re.findall(r"```python\n(.*?)```", page, re.DOTALL)
    ]
    critic_check = next(block for block in blocks if "latent_safety_filter(" in block)
    (export,) = [block for block in blocks if "export_safety_filter(" in block]
    monkeypatch.chdir(tmp_path)  # the snippet writes its program to the working folder
    namespace = {}
    exec(critic_check, namespace)
    exec(export, namespace)  # continues the first snippet
    assert (tmp_path / "anysafe_dubins.pt2").is_file()
    out = namespace["out"]
    assert out["action"].shape == (4, 1) and out["filtered"].dtype == torch.bool
    assert torch.isfinite(out["latent"]).all()


def test_the_validation_and_test_sets_share_no_constraint_and_no_start(finished_dubins_smoke):
    from recipes.dubins.closed_loop import rollout_assignment
    from recipes.dubins.context import evaluation_contexts
    from recipes.dubins.filters import VARIANTS, filter_parts

    config = smoke(finished_dubins_smoke)
    artefacts = RECIPE.artefacts(config)
    fixed = filter_parts(config, artefacts).fixed_latent
    contexts = evaluation_contexts(config, artefacts, fixed)
    assert [context.split for context in contexts.values()] == ["validation", "test"]
    validation, test = contexts.values()
    assert validation.seed != test.seed
    assert not (validation.centres[:, None] == test.centres[None]).all(-1).any()
    assert torch.cdist(validation.constraint_latents, test.constraint_latents).min() > 0
    for facing in (None, config.evaluation.hard_facing):
        hard = dataclasses.replace(
            config, evaluation=dataclasses.replace(config.evaluation, facing=facing)
        )
        starts = [
            rollout_assignment(hard, VARIANTS["anysafe"], context, 0.5)[2]
            for context in (validation, test)
        ]
        assert not (starts[0][:, None] == starts[1][None]).all(-1).any()


def test_the_evaluation_draws_nothing_from_the_global_generator(finished_dubins_smoke, tmp_path):
    # Each measurement seeds its own generator, so what ran before cannot move a number: an
    # evaluation after another global seed gives the run's own metrics.
    from conftest import metric_differences
    from recipes.dubins.evaluate import evaluate_filters

    shutil.copytree(finished_dubins_smoke, tmp_path / "run")
    config = smoke(tmp_path / "run")
    recorded = json.loads((tmp_path / "run" / "metrics.json").read_text())
    torch.manual_seed(12345)
    measured = evaluate_filters(config, RECIPE.artefacts(config))
    recorded = {key: value for key, value in recorded.items() if key not in ("seconds", "run_dir")}
    del measured["run_dir"]
    assert not metric_differences(measured, recorded)
