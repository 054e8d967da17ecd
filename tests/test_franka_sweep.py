import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs import GymEnv
from torchrl.envs.utils import check_env_specs

from anysafe_trl.envs import FRANKA_SWEEP_ID
from anysafe_trl.tasks.franka_sweep import (
    FrankaSweepConfig,
    FrankaSweepEnv,
    SweepTowardPolicy,
    TableRegion,
    render_constraint_scenes,
)

RED = np.array([0.85, 0.15, 0.15]) * 255


@pytest.fixture(scope="module")
def env():
    env = FrankaSweepEnv(num_objects=3, image_size=128)
    yield env
    env.close()


def red_centroid(image: np.ndarray) -> np.ndarray:
    """(column, row) centroid of the first object's pixels (the only red thing in the scene)."""
    mask = (image[..., 0] > 120) & (image[..., 1] < 70) & (image[..., 2] < 70)
    rows, columns = np.nonzero(mask)
    assert len(rows) > 3, "the red object is not visible"
    return np.array([columns.mean() + 0.5, rows.mean() + 0.5])


def test_gymnasium_env_checker_passes():
    env = FrankaSweepEnv(num_objects=3)
    check_env(env, skip_render_check=True)
    env.close()


def test_registered_id_works_with_gymnasium_make_and_torchrl_gymenv():
    env = gym.make(FRANKA_SWEEP_ID, num_objects=4)
    assert env.spec.max_episode_steps == 100
    env.close()
    torchrl_env = GymEnv(FRANKA_SWEEP_ID, num_objects=3)
    check_env_specs(torchrl_env, seed=0)
    rollout = torchrl_env.rollout(5)
    assert rollout["next", "pixels"].shape == (5, 64, 64, 3)
    assert rollout["next", "object_positions"].shape == (5, 3, 2)
    torchrl_env.close()


def test_brush_tracks_its_target_under_random_actions(env):
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    errors, heights = [], []
    for _ in range(100):
        *_, info = env.step(rng.uniform(-1, 1, 3))
        errors.append(info["tracking_error"])
        heights.append(info["brush_height"])
    # Stated bounds: 1.5 cm mean and 5 cm worst planar error, head centre within 1 cm of 2.1 cm.
    assert np.mean(errors) < 0.015
    assert np.max(errors) < 0.05
    assert 0.011 < np.min(heights) and np.max(heights) < 0.031


def test_sweeping_pushes_the_object_in_front_and_leaves_the_others():
    env = FrankaSweepEnv(num_objects=3, pixels=False)
    objects = np.array([[0.47, 0.0], [0.6, 0.25], [0.6, -0.25]])
    obs, _ = env.reset(seed=0, options={"object_positions": objects, "brush_pose": [0.35, 0, 0]})
    for _ in range(12):
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0]))
    moved = obs["object_positions"] - objects
    assert moved[0, 0] > 0.08
    assert np.abs(moved[1:]).max() < 1e-3
    assert "pixels" not in obs


def test_object_pixels_are_where_the_object_is_drawn(env):
    obs, _ = env.reset(seed=5, options={"brush_pose": [0.32, 0.25, 0.0]})
    centroid = red_centroid(obs["pixels"])
    assert np.abs(centroid - obs["object_pixels"][0]).max() < 2.0


@pytest.mark.parametrize("camera", [{}, {"camera_position": (0.9, 0.0, 0.7), "camera_fovy": 48.0}])
def test_unproject_returns_the_boxes_table_positions_from_their_pixels(camera):
    env = FrankaSweepEnv(pixels=False, **camera)
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(
        env.unproject(obs["object_pixels"]), obs["object_positions"], atol=1e-5
    )
    env.close()


def test_constraint_image_shows_objects_in_the_region_and_restores_the_scene(env):
    obs, _ = env.reset(seed=1, options={"brush_pose": [0.32, -0.25, 0.0]})
    region = TableRegion(0.6, 0.7, 0.15, 0.3)
    image = env.constraint_image(region, seed=0, count=1)
    corners = np.array([[x, y, 0.0] for x in (0.6, 0.7) for y in (0.15, 0.3)])
    columns, rows = env.project(corners).T
    column, row = red_centroid(image)
    assert columns.min() <= column <= columns.max() and rows.min() <= row <= rows.max()
    assert not np.array_equal(image, obs["pixels"])
    again = env._observation()
    np.testing.assert_array_equal(again["pixels"], obs["pixels"])
    np.testing.assert_array_equal(again["object_positions"], obs["object_positions"])


def test_same_seed_and_actions_give_identical_episodes():
    def episode():
        env = FrankaSweepEnv(num_objects=4)
        obs, _ = env.reset(seed=7)
        frames = [obs["pixels"]]
        for action in np.random.default_rng(1).uniform(-1, 1, (10, 3)):
            obs, *_ = env.step(action)
            frames.append(obs["pixels"])
        env.close()
        return np.stack(frames), obs["object_positions"]

    first, second = episode(), episode()
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_objects": 7}, "num_objects must be in 3..5"),
        ({"image_size": 100}, "image_size must be one of"),
        ({"physics_dt": 0.003}, "multiple of physics_dt"),
        ({"max_yaw": 3.0}, "max_yaw"),
    ],
)
def test_bad_config_raises(overrides, message):
    with pytest.raises(ValueError, match=message):
        FrankaSweepConfig(**overrides)


def test_bad_actions_and_options_raise(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(3,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action contains NaN"):
        env.step(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"object_positions must have shape \(3, 2\)"):
        env.reset(options={"object_positions": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="render_mode"):
        FrankaSweepEnv(render_mode="human")
    with pytest.raises(ValueError, match="too small for 3 objects"):
        env.constraint_image(TableRegion(0.5, 0.58, 0.0, 0.08))


def test_scripted_sweeper_brings_an_object_to_its_goal():
    env = FrankaSweepEnv(num_objects=4, pixels=False)
    goal = np.array([0.62, 0.2])
    policy = SweepTowardPolicy(torch.tensor(goal))
    obs, _ = env.reset(seed=2)
    start = np.linalg.norm(obs["object_positions"] - goal, axis=-1).min()
    for _ in range(40):
        td = TensorDict({k: torch.as_tensor(obs[k]) for k in ("proprio", "object_positions")})
        obs, *_ = env.step(policy(td)["action"].numpy())
    assert start > 0.1
    assert np.linalg.norm(obs["object_positions"] - goal, axis=-1).min() < 0.04


def test_constraint_scenes_pack_every_object_into_their_region_and_label_it():
    config = FrankaSweepConfig(num_objects=4, image_size=128)
    scenes = render_constraint_scenes(3, config, region_size=0.14, seed=3, progress=False)
    assert scenes["pixels"].shape == (3, 3, 128, 128) and scenes["pixels"].dtype == torch.uint8
    for scene in scenes:
        region = TableRegion(*scene["region"].tolist())
        assert region.contains(scene["object_positions"].numpy()).all()
        assert region.x_max - region.x_min == pytest.approx(0.14, abs=1e-6)
        # the labels are where the objects are drawn
        column, row = red_centroid(scene["pixels"].permute(1, 2, 0).numpy())
        assert np.abs(np.array([column, row]) - scene["object_pixels"][0].numpy()).max() < 2.0
    again = render_constraint_scenes(3, config, region_size=0.14, seed=3, progress=False)
    assert torch.equal(scenes["pixels"], again["pixels"])
    with pytest.raises(ValueError, match="does not fit"):
        render_constraint_scenes(1, config, region_size=0.6, progress=False)
