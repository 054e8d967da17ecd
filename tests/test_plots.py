import math

import torch

from anysafe_trl.tasks.dubins import (
    AvoidGrid,
    DubinsAvoidSet,
    heading_slice_states,
    plot_heading_slices,
)


def test_heading_slice_figure_is_written_with_one_panel_per_heading(tmp_path):
    truth = DubinsAvoidSet.solve(0.5, grid=AvoidGrid(extent=2.4, num_xy=49, num_theta=24))
    seen = []

    def learned(states):
        seen.append(states.shape)
        return (states[:, :2] - torch.tensor([0.2, 0.0])).norm(dim=-1) - 0.6

    figure = plot_heading_slices(
        truth, (0.2, 0.0), learned_value=learned, resolution=41, path=tmp_path / "slices.png"
    )
    assert (tmp_path / "slices.png").stat().st_size > 10_000
    assert len(figure.axes) == 3
    assert seen == [torch.Size([3 * 41 * 41, 3])]
    assert [ax.get_title() for ax in figure.axes] == ["heading 0°", "heading 45°", "heading 90°"]


def test_slice_states_hold_their_heading():
    states = heading_slice_states([0.0, math.pi / 2], half_width=1.0, resolution=3)
    assert states[1, ..., 2].eq(math.pi / 2).all()
    assert states[0, 0, 0, :2].tolist() == [-1.0, -1.0] and states[0, 2, 0, :2].tolist() == [
        -1.0,
        1.0,
    ]
