import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from anysafe_trl.tasks.dubins import DubinsCarEnv, DubinsCarParams, dubins_step, render_dubins


def reset_at(env, states):
    states = torch.as_tensor(states, dtype=torch.float32)
    return env.reset(TensorDict(state=states, batch_size=env.batch_size), set_state=True)


def step_with(env, td, actions):
    td["action"] = torch.as_tensor(actions, dtype=torch.float32).reshape(*env.batch_size, 1)
    return env.step(td)["next"]


def test_step_matches_hand_computed_euler_step():
    env = DubinsCarEnv(num_envs=1, from_pixels=False)
    td = reset_at(env, [[0.3, -0.2, math.pi / 3]])
    nxt = step_with(env, td, [0.4])
    expected = torch.tensor(
        [
            0.3 + 0.05 * math.cos(math.pi / 3),
            -0.2 + 0.05 * math.sin(math.pi / 3),
            math.pi / 3 + 0.05 * 1.25 * 0.4,
        ]
    )
    torch.testing.assert_close(nxt["state"][0], expected)
    torch.testing.assert_close(
        nxt["proprio"][0], torch.stack((expected[2].cos(), expected[2].sin()))
    )
    assert nxt["step_count"].item() == 1


def test_step_uses_heading_before_the_turn_and_wraps_it():
    params = DubinsCarParams()
    state = torch.tensor([[0.0, 0.0, math.pi - 0.01]])
    nxt = dubins_step(state, torch.ones(1, 1), params)
    assert nxt[0, 0] == pytest.approx(0.05 * math.cos(math.pi - 0.01))
    assert nxt[0, 2] == pytest.approx(math.pi - 0.01 + 0.0625 - 2 * math.pi)


def test_actions_outside_the_unit_interval_are_clipped():
    params = DubinsCarParams()
    state = torch.zeros(2, 3)
    torch.testing.assert_close(
        dubins_step(state, torch.tensor([[5.0], [-5.0]]), params),
        dubins_step(state, torch.tensor([[1.0], [-1.0]]), params),
    )


def test_leaving_the_box_terminates_without_truncating():
    env = DubinsCarEnv(num_envs=3, from_pixels=False)
    td = reset_at(env, [[1.48, 0.0, 0.0], [1.4, 0.0, 0.0], [0.0, -1.47, -math.pi / 2]])
    nxt = step_with(env, td, [0.0, 0.0, 0.0])
    assert nxt["terminated"].squeeze(-1).tolist() == [True, False, True]
    assert nxt["done"].squeeze(-1).tolist() == [True, False, True]
    assert not nxt["truncated"].any()


def test_step_limit_truncates():
    env = DubinsCarEnv(num_envs=1, from_pixels=False, max_steps=3)
    td = reset_at(env, [[0.0, 0.0, 0.0]])
    flags = []
    for _ in range(3):
        nxt = step_with(env, td, [0.0])
        flags.append((nxt["truncated"].item(), nxt["terminated"].item(), nxt["done"].item()))
        td = nxt
    assert flags == [(False, False, False), (False, False, False), (True, False, True)]


def test_done_cars_are_reset_alone_during_rollouts():
    env = DubinsCarEnv(num_envs=2, from_pixels=False, max_steps=4, seed=0)
    start = reset_at(env, [[1.48, 0.0, 0.0], [0.0, 0.0, 0.0]])

    def straight(td):
        return td.set("action", torch.zeros(2, 1))

    rollout = env.rollout(
        6, straight, tensordict=start, auto_reset=False, break_when_any_done=False
    )
    # the first car leaves the arena at once and is reset; the second drives on to its limit
    assert rollout["step_count"].squeeze(-1).tolist() == [[0, 0, 1, 2, 3, 0], [0, 1, 2, 3, 0, 1]]
    torch.testing.assert_close(rollout["state"][1, 3, :2], torch.tensor([0.15, 0.0]))


@pytest.mark.parametrize("from_pixels", [True, False])
def test_specs_are_consistent(from_pixels):
    check_env_specs(DubinsCarEnv(num_envs=3, image_size=16, from_pixels=from_pixels, seed=1))


def test_many_cars_are_one_batch_and_pixels_match_the_renderer():
    env = DubinsCarEnv(num_envs=5, image_size=32, seed=2)
    rollout = env.rollout(3)
    assert rollout.batch_size == (5, 3)
    assert rollout["pixels"].shape == (5, 3, 3, 32, 32)
    assert rollout["pixels"].dtype == torch.uint8
    assert torch.equal(rollout["next", "pixels"], render_dubins(rollout["next", "state"], 32))


def test_same_seed_same_rollout_and_other_seed_differs():
    def states(seed):
        env = DubinsCarEnv(num_envs=4, from_pixels=False, seed=seed)
        torch.manual_seed(123)  # the random policy of rollout() draws from the global generator
        return env.rollout(10)["next", "state"]

    assert torch.equal(states(7), states(7))
    assert not torch.equal(states(7), states(8))


def test_reset_distribution_follows_the_protocol():
    env = DubinsCarEnv(num_envs=20000, from_pixels=False, seed=0)
    state = env.reset()["state"]
    assert state[:, :2].abs().max() <= 1.4
    assert state[:, :2].mean(0).abs().max() < 0.05
    toward_centre = torch.atan2(-state[:, 1], -state[:, 0])
    # heading = toward-centre + N(0, 1): E[cos(noise)] = exp(-1/2)
    alignment = torch.cos(state[:, 2] - toward_centre).mean()
    assert alignment.item() == pytest.approx(math.exp(-0.5), abs=0.02)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(num_envs=0), "num_envs"),
        (dict(image_size=7), "image_size"),
        (dict(image_size=64.0), "image_size"),
        (dict(dt=-0.1), "dt"),
        (dict(speed=float("nan")), "speed"),
        (dict(start_half_width=2.0), "start_half_width"),
        (dict(max_steps=0), "max_steps"),
        (dict(heading_noise_std=-1.0), "heading_noise_std"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DubinsCarEnv(**kwargs)


def test_bad_reset_states_raise():
    env = DubinsCarEnv(num_envs=2, from_pixels=False)
    with pytest.raises(ValueError, match="shape"):
        reset_at(env, [[0.0, 0.0]] * 2)
    with pytest.raises(ValueError, match="NaN"):
        reset_at(env, [[0.0, float("nan"), 0.0]] * 2)
