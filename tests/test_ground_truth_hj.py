"""Agreement with hj_reachability; skipped unless the optional ``[gt]`` extra is installed."""

import numpy as np
import pytest

pytest.importorskip("hj_reachability")

from anysafe_trl.tasks.dubins import AvoidGrid, DubinsAvoidSet
from benchmarks.ground_truth_agreement import agreement  # noqa: E402
from benchmarks.hj_reference import hj_dubins_avoid_value  # noqa: E402


def test_signs_agree_with_hj_reachability_on_a_coarse_grid():
    grid = AvoidGrid(extent=2.4, num_xy=49, num_theta=24)
    ours = DubinsAvoidSet.solve(0.5, grid=grid).values.permute(2, 1, 0).numpy()
    reference = hj_dubins_avoid_value(2.4, 49, 24, 0.5, horizon=3.0)
    x, y, _ = (axis.numpy() for axis in grid.nodes())
    inside = np.broadcast_to(
        (np.abs(x)[:, None, None] <= 1.1) & (np.abs(y)[None, :, None] <= 1.1), ours.shape
    )
    result = agreement(ours, reference, inside)
    assert result["sign agreement"] >= 0.985
    assert result["sign agreement where |V| > 0.05"] >= 0.999
