import math

import pytest
import torch

from anysafe_trl.tasks.dubins import (
    AvoidGrid,
    DubinsAvoidSet,
    DubinsCarParams,
    EulerAvoidSet,
    dubins_step,
)


def _head_on_escape_distance(truth: EulerAvoidSet) -> float:
    """Smallest distance from which a car heading straight at the disk is safe."""
    distances = torch.linspace(0.9, 1.2, 3001, dtype=torch.float64)
    states = torch.stack((-distances, torch.zeros_like(distances), torch.zeros_like(distances)), -1)
    return distances[truth.is_safe(states, torch.zeros(2, dtype=torch.float64))].min().item()


def test_euler_set_needs_more_room_than_the_continuous_car():
    euler = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
    nearly_continuous = EulerAvoidSet(0.5, speed=1.0, dt=0.001, max_turn_rate=1.25)
    # Continuous time: the turning circle (radius 0.8) clears the disk from sqrt(1.3^2 - 0.8^2) m.
    assert _head_on_escape_distance(nearly_continuous) == pytest.approx(
        math.sqrt(1.3**2 - 0.8**2), abs=2e-3
    )
    assert _head_on_escape_distance(euler) == pytest.approx(1.0505, abs=1e-3)


def test_euler_set_with_a_small_step_agrees_with_the_continuous_solve():
    solved = DubinsAvoidSet.solve(0.5, grid=AvoidGrid(extent=2.4, num_xy=97, num_theta=48))
    states = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0))
    states[:, :2] = (2 * states[:, :2] - 1) * 1.5
    states[:, 2] = (2 * states[:, 2] - 1) * math.pi
    centre = torch.zeros(2)
    small_step = EulerAvoidSet(0.5, speed=1.0, dt=0.002, max_turn_rate=1.25)
    clear = solved.value(states, centre).abs() > 0.06  # away from the solve's grid error
    agree = small_step.is_safe(states, centre) == solved.is_safe(states, centre)
    assert agree[clear].all()


def test_no_action_sequence_escapes_from_a_state_the_euler_set_calls_unsafe():
    params = DubinsCarParams()
    truth = EulerAvoidSet(0.5, speed=params.speed, dt=params.dt, max_turn_rate=params.max_turn_rate)
    generator = torch.Generator().manual_seed(1)
    states = torch.rand(20000, 3, generator=generator)
    states[:, :2] = (2 * states[:, :2] - 1) * 1.5
    states[:, 2] = (2 * states[:, 2] - 1) * math.pi
    value = truth.value(states, torch.zeros(2))
    borderline = states[(value < 0) & (value > -0.02)][:20]
    assert len(borderline) == 20
    tries = 500
    starts = borderline.repeat_interleave(tries, 0)
    # Piecewise-constant turn commands: 4 segments of random lengths and signs.
    switches = torch.randint(1, 40, (len(starts), 4), generator=generator).cumsum(1)
    signs = torch.randint(-1, 2, (len(starts), 4), generator=generator).float()
    state, closest = starts, starts[:, :2].norm(dim=-1)
    for t in range(160):
        segment = (t >= switches).sum(1).clamp(max=3)
        action = signs.gather(1, segment[:, None])
        state = dubins_step(state, action, params)
        closest = torch.minimum(closest, state[:, :2].norm(dim=-1))
    ends_safe = truth.value(state, torch.zeros(2)) > 0
    escaped = (closest > 0.5) & ends_safe
    assert not escaped.any()


def test_euler_set_names_bad_input():
    truth = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        truth.value(torch.zeros(4, 2), torch.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        truth.value(torch.full((1, 3), float("nan")), torch.zeros(2))
    with pytest.raises(ValueError, match="dt must be positive"):
        EulerAvoidSet(0.5, speed=1.0, dt=0.0, max_turn_rate=1.25)
