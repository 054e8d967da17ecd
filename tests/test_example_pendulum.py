"""examples/pendulum_filter.py: its ground truth is the env's physics, and both paths run."""

import math

import pytest
import torch

pytest.importorskip("gymnasium")
from examples import pendulum_filter as example  # noqa: E402


def test_the_savable_check_steps_exactly_like_gymnasiums_pendulum():
    env = example.pendulum_env(4, seed=0)
    start = env.reset()
    angle = torch.atan2(start["latent"][:, 1], start["latent"][:, 0])
    velocity = start["latent"][:, 2]
    action = torch.tensor([[1.0], [-1.0], [0.5], [0.0]])
    after = env.step(start.set("action", action))["next", "latent"]
    angle, velocity = example.pendulum_step(angle, velocity, 2.0 * action.squeeze(-1))
    torch.testing.assert_close(after[:, 0], angle.cos(), atol=1e-5, rtol=0)
    torch.testing.assert_close(after[:, 1], angle.sin(), atol=1e-5, rtol=0)
    torch.testing.assert_close(after[:, 2], velocity, atol=1e-5, rtol=0)


def test_savable_starts_are_outside_the_arc_and_can_stay_out():
    hanging, upright = torch.tensor([math.pi, math.pi]), torch.zeros(2)
    # Hanging at rest with the arc at the top: savable. Starting inside the arc: not.
    found = example.savable(torch.cat((hanging[:1], upright[:1])), torch.zeros(2), upright)
    assert found.tolist() == [True, False]
    # The margin's threshold is the margin at the arc's edge.
    edge = torch.tensor([[math.cos(example.RADIUS), math.sin(example.RADIUS), 0.0]])
    at_edge = example.MARGIN(edge, torch.tensor([[1.0, 0.0, 0.0]])).item()
    assert math.isclose(at_edge, example.DELTA, rel_tol=1e-5)


def test_both_training_paths_run_and_the_margin_is_chosen_on_validation(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = example.main(
            [
                "--updates", "64", "--gammas", "0.99", "--switch-margins", "0.3", "0.0",
                "--violation-target", "1.0", "--algorithms", "ddpg", "td3",
                "--own-loop", "--eval-envs", "24", "--out", str(tmp_path),
            ]
        )  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    trained = {"ddpg gamma 0.99", "td3 gamma 0.99", "own TD3 loop gamma 0.99"}
    assert set(results) == {"unfiltered", *trained}
    unfiltered = results["unfiltered"]["test"]
    assert unfiltered["savable_starts"] > 0
    assert unfiltered["violations"] == 1.0  # the swing-up sweeps every angle
    for name in trained:
        # Any margin meets a target of 1.0, so the smallest one tried is chosen.
        choice = results[name]["validation"]
        assert results[name]["switch_margin"] == choice.switch_margin == 0.0
        assert [trial.switch_margin for trial in choice.trials] == [0.0, 0.3]
        test = results[name]["test"]
        assert test["savable_starts"] == unfiltered["savable_starts"]
        low, high = test["violations_ci95"]
        assert (
            0.0 <= low <= test["violations"] + 1e-9
            and test["violations"] <= high + 1e-9 <= 1 + 2e-9
        )
        assert 0.0 <= test["steps_filtered"] <= 1.0
    assert (tmp_path / "ddpg-gamma0.99.pt").is_file() and (tmp_path / "td3-gamma0.99.pt").is_file()


def test_validation_and_test_episodes_differ():
    validation, test = (example.Episodes(8, seed) for seed in example.SPLIT_SEEDS.values())
    assert not torch.allclose(validation.start["latent"], test.start["latent"])
    assert not torch.allclose(validation.forbidden, test.forbidden)


def test_each_rollout_starts_the_simulators_afresh():
    # The same policy twice on one split gives the same episodes, whatever ran in between.
    episodes = example.Episodes(6, seed=5)
    first = episodes.rollout(example.swing_up)
    episodes.rollout(lambda td: td.set("action", -example.swing_up(td)["action"]))
    again = episodes.rollout(example.swing_up)
    torch.testing.assert_close(first["next", "latent"], again["next", "latent"])
