import math

import pytest
import torch

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.tasks.dubins import AvoidGrid, DubinsAvoidSet

EPS = 0.5
TURNING_RADIUS = 1.0 / 1.25
COARSE = AvoidGrid(extent=2.4, num_xy=97, num_theta=48)


@pytest.fixture(scope="module")
def truth():
    return DubinsAvoidSet.solve(EPS, grid=COARSE)


def grid_states(grid):
    x, y, theta = grid.nodes()
    t, yy, xx = torch.meshgrid(theta, y, x, indexing="ij")
    return torch.stack((xx, yy, t), -1)


def test_solve_converges_and_reports_its_stopping_rule(truth):
    assert truth.info["last_change"] <= truth.info["tolerance"]
    assert 1 < truth.info["iterations"] < 200


def test_value_never_exceeds_the_margin(truth):
    states = grid_states(COARSE)
    margin = states[..., :2].norm(dim=-1) - EPS
    assert (truth.values <= margin + 1e-6).all()


@pytest.mark.parametrize("distance", [0.6, 0.9, 1.4])
def test_driving_straight_away_keeps_the_margin(truth, distance):
    angles = torch.linspace(-math.pi, math.pi, 9)[:-1]
    positions = distance * torch.stack((angles.cos(), angles.sin()), -1)
    states = torch.cat((positions, angles[:, None]), -1)  # heading = direction away from the disk
    torch.testing.assert_close(
        truth.value(states, torch.zeros(2)), torch.full((8,), distance - EPS), atol=2e-3, rtol=0
    )


@pytest.mark.parametrize("distance", [0.55, 0.8, 1.0, 1.1, 1.3, 1.6])
def test_heading_straight_at_the_disk_matches_the_full_turn(truth, distance):
    # The best escape is a full turn; its closest approach is sqrt(D^2 + R^2) - R.
    closest = math.sqrt(distance**2 + TURNING_RADIUS**2) - TURNING_RADIUS
    expected = min(distance, closest) - EPS
    value = truth.value(torch.tensor([[-distance, 0.0, 0.0]]), torch.zeros(2)).item()
    assert value == pytest.approx(expected, abs=0.01)
    unavoidable = distance < math.sqrt((EPS + TURNING_RADIUS) ** 2 - TURNING_RADIUS**2)
    assert (value <= 0) == unavoidable


def test_the_set_is_symmetric_about_the_heading_axis(truth):
    values = truth.values  # [theta, y, x]; theta_k -> theta_{-k}, y -> -y
    mirrored = values.flip(1).roll(-1, 0).flip(0)
    torch.testing.assert_close(values, mirrored, atol=1e-5, rtol=0)


def test_translation_invariance_and_batch_broadcasting(truth):
    states = torch.tensor([[-0.7, 0.1, 0.2], [0.4, 0.4, 2.0]])
    shift = torch.tensor([0.3, -0.2])
    shifted = states + torch.cat((shift, torch.zeros(1)))
    torch.testing.assert_close(truth.value(states, torch.zeros(2)), truth.value(shifted, shift))
    many = truth.value(states[:, None], torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.0, 0.3]]))
    assert many.shape == (2, 3)


def test_the_border_does_not_reach_the_evaluation_region():
    small = DubinsAvoidSet.solve(EPS, grid=AvoidGrid(extent=2.4, num_xy=97, num_theta=48))
    large = DubinsAvoidSet.solve(EPS, grid=AvoidGrid(extent=3.6, num_xy=145, num_theta=48))
    generator = torch.Generator().manual_seed(0)
    states = (torch.rand(5000, 3, generator=generator) * 2 - 1) * torch.tensor([1.6, 1.6, math.pi])
    torch.testing.assert_close(
        small.value(states, torch.zeros(2)), large.value(states, torch.zeros(2)), atol=1e-4, rtol=0
    )


def test_headings_wrap_around(truth):
    state = torch.tensor([[-0.8, 0.3, 0.4]])
    turned = state + torch.tensor([0.0, 0.0, 2 * math.pi])
    torch.testing.assert_close(
        truth.value(state, torch.zeros(2)), truth.value(turned, torch.zeros(2))
    )


def test_cache_solves_once_and_reloads(tmp_path, monkeypatch):
    grid = AvoidGrid(extent=2.4, num_xy=41, num_theta=16)
    first = DubinsAvoidSet.cached(tmp_path, EPS, grid=grid)
    [cached_file] = tmp_path.iterdir()

    def no_solve(*args, **kwargs):
        raise AssertionError("the cached solve should have been loaded")

    monkeypatch.setattr(DubinsAvoidSet, "solve", no_solve)
    again = DubinsAvoidSet.cached(tmp_path, EPS, grid=grid)
    assert torch.equal(first.values, again.values)
    assert again.info["iterations"] == first.info["iterations"]
    monkeypatch.undo()
    other = DubinsAvoidSet.cached(tmp_path, 0.3, grid=grid)
    assert other.eps == 0.3 and len(list(tmp_path.iterdir())) == 2
    cached_file.write_bytes(cached_file.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        DubinsAvoidSet.cached(tmp_path, EPS, grid=grid)
    strict = DubinsAvoidSet.cached(tmp_path, EPS, grid=grid, tolerance=1e-8)
    assert strict.info["tolerance"] == 1e-8 and len(list(tmp_path.iterdir())) == 3


def test_loading_with_other_parameters_raises(tmp_path):
    grid = AvoidGrid(extent=2.4, num_xy=41, num_theta=16)
    DubinsAvoidSet.solve(EPS, grid=grid).save(tmp_path / "set.pt")
    with pytest.raises(CheckpointError, match="requested"):
        DubinsAvoidSet.load(tmp_path / "set.pt", expect={"eps": 0.4})
    with pytest.raises(CheckpointError, match="No checkpoint"):
        DubinsAvoidSet.load(tmp_path / "missing.pt")


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: AvoidGrid(num_xy=5), "num_xy"),
        (lambda: AvoidGrid(num_theta=4), "num_theta"),
        (lambda: AvoidGrid(extent=-1.0), "extent"),
        (lambda: DubinsAvoidSet.solve(0.0, grid=COARSE), "eps"),
        (lambda: DubinsAvoidSet.solve(-0.5, grid=COARSE), "eps"),
        (lambda: DubinsAvoidSet.solve(EPS, grid=AvoidGrid(extent=1.5, num_xy=31)), "extent"),
    ],
)
def test_bad_problem_arguments_raise(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_bad_queries_raise(truth):
    with pytest.raises(ValueError, match="NaN"):
        truth.value(torch.tensor([[float("nan"), 0.0, 0.0]]), torch.zeros(2))
    with pytest.raises(ValueError, match="outside the solved square"):
        truth.value(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([3.0, 0.0]))
    with pytest.raises(ValueError, match="states must have shape"):
        truth.value(torch.zeros(4, 2), torch.zeros(2))


def test_a_solve_that_does_not_converge_raises():
    with pytest.raises(RuntimeError, match="did not converge in 2 iterations"):
        DubinsAvoidSet.solve(EPS, grid=AvoidGrid(2.4, 41, 16), max_iterations=2)


def constant_turn(action, batch):
    def policy(td):
        return td.set("action", torch.full((batch, 1), action))

    return policy


def test_labels_hold_in_the_real_discrete_time_env(truth):
    from anysafe_trl.tasks.dubins import DubinsCarEnv, DubinsCarParams, check_rollouts, dubins_step

    generator = torch.Generator().manual_seed(0)
    states = (torch.rand(3000, 3, generator=generator) * 2 - 1) * torch.tensor([1.1, 1.1, math.pi])
    value = truth.value(states, torch.zeros(2))
    safe, unsafe = states[value > 0.05][:200], states[value < -0.05][:200]
    params, turns = DubinsCarParams(), torch.tensor([-1.0, 0.0, 1.0])

    def greedy(td):  # the turn whose next state has the largest ground-truth value
        state = td["state"][:, None, :].expand(-1, 3, -1)
        following = dubins_step(state, turns.view(1, 3, 1).expand(state.shape[0], 3, 1), params)
        return td.set(
            "action", turns[truth.value(following, torch.zeros(2)).argmax(-1)].unsqueeze(-1)
        )

    kept = check_rollouts(
        DubinsCarEnv(num_envs=len(safe), from_pixels=False),
        greedy,
        safe,
        torch.zeros(len(safe), 2),
        EPS,
    )
    assert not kept["failed"].any()
    doomed = torch.ones(len(unsafe), dtype=torch.bool)
    env = DubinsCarEnv(num_envs=len(unsafe), from_pixels=False)
    for turn in turns.tolist():
        doomed &= check_rollouts(
            env, constant_turn(turn, len(unsafe)), unsafe, torch.zeros(len(unsafe), 2), EPS
        )["failed"]
    assert doomed.all()
