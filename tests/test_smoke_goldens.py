"""The smoke-metrics check: exact on structure and integers, tolerant on floats."""

import copy
import json
import math
from pathlib import Path

import pytest

from conftest import metric_differences

RECORDED = json.loads((Path(__file__).parent / "data" / "dubins_smoke_metrics.json").read_text())


def perturbed(change):
    metrics = copy.deepcopy(RECORDED)
    change(metrics)
    return metrics


def test_recorded_metrics_match_themselves():
    assert metric_differences(copy.deepcopy(RECORDED), RECORDED) == []


def test_a_float_drift_below_the_tolerance_passes():
    def drift(metrics):
        metrics["test"]["calibration"]["0.5"]["delta"] *= 1 + 1e-7

    assert metric_differences(perturbed(drift), RECORDED) == []


def test_a_float_change_of_one_in_a_thousand_is_named_with_both_values():
    recorded = RECORDED["test"]["calibration"]["0.5"]["delta"]

    def change(metrics):
        metrics["test"]["calibration"]["0.5"]["delta"] = recorded * (1 + 1e-3)

    differences = metric_differences(perturbed(change), RECORDED)
    assert len(differences) == 1
    assert differences[0].startswith(".test.calibration.0.5.delta: measured ")
    assert repr(recorded * (1 + 1e-3)) in differences[0] and repr(recorded) in differences[0]


@pytest.mark.parametrize(
    ("measured", "recorded", "same"),
    [
        (math.nan, math.nan, True),
        (math.nan, 0.5, False),
        (0.5, math.nan, False),
        (6, 6, True),
        (7, 6, False),  # integers are exact
        (6.0, 6, False),  # so is the type of a leaf
        (True, 1, False),
        ("actor", "actor", True),
        ("refined", "actor", False),
        (None, None, True),
        (None, 0.0, False),
    ],
)
def test_leaves(measured, recorded, same):
    assert (metric_differences({"x": measured}, {"x": recorded}) == []) is same


def test_missing_and_extra_keys_and_list_lengths_are_named():
    differences = metric_differences({"a": 1, "b": [1.0, 2.0]}, {"a": 1, "c": 2, "b": [1.0]})
    assert sorted(differences) == [
        ".b: 2 items, recorded 1",
        ".c: missing",
    ]
