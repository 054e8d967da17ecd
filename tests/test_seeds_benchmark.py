from pathlib import Path

from benchmarks.seeds import HEADLINES, read_figure, recipe_command, spread


def test_every_stage_gets_the_seed_or_only_the_filter():
    everything = recipe_command("dubins", "smoke", Path("runs/x"), 2, "all", ["--threads", "2"])
    assert everything[-3:] == ["--no-progress", "--threads", "2"]
    for option in ("--collect.seed", "--projector.seed", "--calibration.seed"):
        assert everything[everything.index(option) + 1] == "2"
    filter_only = recipe_command("dubins", "smoke", Path("runs/x"), 2, "filter", [])
    assert "--collect.seed" not in filter_only and "--filter.training.seed" in filter_only


def test_the_summary_reads_the_test_set_and_skips_missing_figures():
    metrics = {"test": {"variants": {"anysafe": {"fpr": 0.04}}}}
    assert read_figure(metrics, HEADLINES["dubins"]["FPR"]) == 0.04
    assert read_figure(metrics, HEADLINES["dubins"]["Hard-start safe rate"]) is None
    summary = spread([0.02, None, 0.05])
    assert (summary["min"], summary["max"]) == (0.02, 0.05)
    assert abs(summary["mean"] - 0.035) < 1e-12
    assert spread([None])["mean"] is None
