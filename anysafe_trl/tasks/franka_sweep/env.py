"""The Franka sweep task as a gymnasium env: a Franka Panda sweeping boxes across a table.

The policy moves the brush in the table plane; inverse kinematics turns that into joint targets
for the arm's position actuators.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from anysafe_trl.tasks.franka_sweep.config import (
    _ARM_JOINTS,
    _GEOM_GROUP,
    _HOME_POSTURE,
    _OBJECT_HALF_SIZE,
    FrankaSweepConfig,
)
from anysafe_trl.tasks.franka_sweep.ik import _BrushIK
from anysafe_trl.tasks.franka_sweep.regions import TableRegion
from anysafe_trl.tasks.franka_sweep.scene import _build_model, _render_failure_message

__all__ = ["FrankaSweepEnv"]


def _packed_positions(region: TableRegion, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` object centres in distinct cells of a grid over ``region``, apart and inside."""
    columns = math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    width = (region.x_max - region.x_min) / columns
    height = (region.y_max - region.y_min) / rows
    # Half the extent of a box turned by up to 0.2 rad.
    extent = _OBJECT_HALF_SIZE[0] * (math.cos(0.2) + math.sin(0.2))
    if min(width, height) < 2 * extent:
        raise ValueError(
            f"FrankaSweepEnv.constraint_image: {region} is too small for {count} objects "
            f"({columns} x {rows} cells of at least {2 * extent:.3f} m)."
        )
    cells = rng.permutation(columns * rows)[:count]
    low = np.stack(
        (region.x_min + (cells % columns) * width, region.y_min + (cells // columns) * height), 1
    )
    size = np.array([width, height])
    return low + extent + rng.uniform(0, 1, (count, 2)) * (size - 2 * extent)


class FrankaSweepEnv(gym.Env):
    """A Franka Panda with a flat brush sweeping 3 to 5 boxes on a table (MuJoCo).

    Action ``(dx, dy, dyaw)`` in ``[-1, 1]^3`` moves the brush's target pose by
    ``action * step_size`` (clipped to the workspace) at 12.5 Hz; damped-least-squares inverse
    kinematics turns the target into joint targets for the arm's position actuators, ramped
    over the first half of each step's physics substeps; the arm is gravity compensated and the
    brush head stays 3 mm above the table, so it really pushes what it meets. The env has no
    task reward (0): tasks and failures are defined by whoever uses it, from the privileged
    observations. An episode terminates when an object falls off the table.

    Observations (a dict):

    - ``"pixels"``: ``uint8 [H, W, 3]`` from the fixed third-person camera (unless
      ``pixels=False``);
    - ``"proprio"``: the brush's measured ``(x, y, yaw)``;
    - ``"object_positions"``: ``[num_objects, 2]`` table-plane positions (privileged);
    - ``"object_pixels"``: ``[num_objects, 2]`` (column, row) image coordinates of the
      objects' centres (privileged; pixel units, ``(0, 0)`` the top-left corner).

    Rendering is headless (``MUJOCO_GL=egl`` by default, ``osmesa`` works too; set it before
    mujoco is first imported), with shadows and multisampling off and the arm's collision
    meshes drawn instead of its visual ones: hundreds of frames per second on one CPU core.

    Args:
        config: scene, control and camera settings (keyword arguments override its fields).
        render_mode: ``"rgb_array"`` or ``None``.
        **overrides: fields of [`FrankaSweepConfig`][].

    Examples:
        >>> import gymnasium as gym
        >>> import anysafe_trl.envs  # registers anysafe_trl/FrankaSweep-v0
        >>> env = gym.make("anysafe_trl/FrankaSweep-v0", num_objects=3)
        >>> obs, info = env.reset(seed=0)
        >>> obs["pixels"].shape, obs["object_positions"].shape
        ((64, 64, 3), (3, 2))
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> bool(info["tracking_error"] < 0.03)
        True
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 12.5}

    def __init__(
        self,
        config: FrankaSweepConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        config = dataclasses.replace(config or FrankaSweepConfig(), **overrides)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(
                f"FrankaSweepEnv: render_mode must be 'rgb_array' or None, got {render_mode!r}."
            )
        self.config = config
        self.render_mode = render_mode
        self.model = _build_model(config)
        self.data = mujoco.MjData(self.model)
        self._ik = _BrushIK(self.model, config.ik_iterations)
        self._objects = [
            self.model.joint(f"object{i}").qposadr[0] for i in range(config.num_objects)
        ]
        self._object_dofs = [
            self.model.joint(f"object{i}").dofadr[0] for i in range(config.num_objects)
        ]
        self._brush = self.model.site("brush").id
        self._camera = self.model.camera("third_person").id
        self._step_size = np.array(config.step_size)
        self._renderer: mujoco.Renderer | None = None
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[:] = 0
        self._scene_option.geomgroup[_GEOM_GROUP] = 1
        self._scene_option.geomgroup[3] = 1  # the arm's collision meshes
        size, count = config.image_size, config.num_objects
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        observations = {
            "proprio": spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
            "object_positions": spaces.Box(-np.inf, np.inf, shape=(count, 2), dtype=np.float32),
            "object_pixels": spaces.Box(-np.inf, np.inf, shape=(count, 2), dtype=np.float32),
        }
        if config.pixels:
            observations["pixels"] = spaces.Box(0, 255, shape=(size, size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(observations)
        self._target = np.zeros(3)
        self._joint_target = _HOME_POSTURE.copy()

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Place the brush and the objects; ``options`` may fix either.

        Args:
            seed: seed of the env's random generator.
            options: ``"object_positions"`` (``[num_objects, 2]``) and/or ``"brush_pose"``
                (``(x, y, yaw)``); random otherwise.

        Returns:
            The first observation and an info dict.
        """
        super().reset(seed=seed)
        options = options or {}
        config = self.config
        pose = options.get("brush_pose")
        if pose is None:
            xy = config.start_area.sample(self.np_random, 1)[0]
            pose = np.array([xy[0], xy[1], self.np_random.uniform(-0.5, 0.5)])
        pose = self._clip_pose(self._check_vector(pose, (3,), "brush_pose"))
        positions = options.get("object_positions")
        if positions is None:
            positions = self._spread(config.object_area, self.np_random)
        positions = self._check_vector(positions, (config.num_objects, 2), "object_positions")
        mujoco.mj_resetData(self.model, self.data)
        joints = self._ik.solve(pose, _HOME_POSTURE, iterations=100)
        self.data.qpos[self._ik.qpos] = joints
        self.data.ctrl[: len(_ARM_JOINTS)] = joints
        self._place_objects(positions, self.np_random.uniform(-math.pi, math.pi, len(positions)))
        mujoco.mj_forward(self.model, self.data)
        self._target, self._joint_target = pose, joints
        return self._observation(), self._info()

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Move the brush target by ``action * step_size`` and simulate one control period."""
        action = self._check_vector(action, (3,), "action")
        self._target = self._clip_pose(self._target + np.clip(action, -1, 1) * self._step_size)
        goal = self._ik.solve(self._target, self._joint_target)
        start, ramp = self._joint_target, max(self.config.substeps // 2, 1)
        for substep in range(self.config.substeps):
            fraction = min(1.0, (substep + 1) / ramp)
            self.data.ctrl[: len(_ARM_JOINTS)] = start + fraction * (goal - start)
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)  # image and positions of the same state
        self._joint_target = goal
        heights = self.data.qpos[np.array(self._objects) + 2]
        terminated = bool(np.any(heights < -0.05))
        return self._observation(), 0.0, terminated, False, self._info()

    def render(self) -> np.ndarray | None:
        """The camera image (``rgb_array`` mode), as in ``"pixels"``."""
        if self.render_mode != "rgb_array":
            return None
        return self._render()

    def close(self) -> None:
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ constraint images
    def constraint_image(
        self, region: TableRegion, *, seed: int | None = None, count: int | None = None
    ) -> np.ndarray:
        """An image of the current scene with objects moved inside ``region``.

        The ``"pixels"`` of [`constraint_observation`][]; see there for the arguments.

        Returns:
            ``uint8 [H, W, 3]``.
        """
        return self.constraint_observation(region, seed=seed, count=count)["pixels"]

    def constraint_observation(
        self, region: TableRegion, *, seed: int | None = None, count: int | None = None
    ) -> dict[str, np.ndarray]:
        """The observation of the current scene with objects moved inside ``region``.

        The env's state is restored afterwards. The brush stays where it is, so the image shows
        what the camera would see if objects had been swept there. The region is divided into a
        grid of one cell per object; each object lies in its own cell, fully inside, turned by
        at most 0.2 rad, so objects never overlap. The privileged entries describe the shown
        scene, so a constraint image can be labelled like any dataset image.

        Args:
            region: where the objects are placed; each cell needs a side of 6 cm at least.
            seed: seed of their positions inside the region.
            count: how many objects to move there (all by default); the others are hidden
                far off the table.

        Returns:
            The keys of a step's observation: ``"pixels"`` (``uint8 [H, W, 3]``, rendered even
            when the env's observations have none), ``"proprio"``, ``"object_positions"`` and
            ``"object_pixels"``.
        """
        count = self.config.num_objects if count is None else count
        if not 1 <= count <= self.config.num_objects:
            raise ValueError(
                f"FrankaSweepEnv.constraint_image: count must be in 1..{self.config.num_objects}, "
                f"got {count}."
            )
        saved_qpos, saved_qvel = self.data.qpos.copy(), self.data.qvel.copy()
        rng = np.random.default_rng(seed)
        inside = _packed_positions(region, count, rng)
        hidden = np.array([[5.0 + i, 5.0] for i in range(self.config.num_objects - count)])
        positions = np.concatenate((inside, hidden.reshape(-1, 2)))
        self._place_objects(positions, rng.uniform(-0.2, 0.2, len(positions)))
        mujoco.mj_forward(self.model, self.data)
        observation = self._observation()
        if "pixels" not in observation:  # a constraint is an image, whatever the env renders
            observation["pixels"] = self._render()
        self.data.qpos[:], self.data.qvel[:] = saved_qpos, saved_qvel
        mujoco.mj_forward(self.model, self.data)
        return observation

    def project(self, points: np.ndarray) -> np.ndarray:
        """Image coordinates ``(column, row)`` of world points ``[..., 3]`` (pixel units)."""
        points = np.asarray(points, dtype=np.float64)
        rotation = self.data.cam_xmat[self._camera].reshape(3, 3)
        local = (points - self.data.cam_xpos[self._camera]) @ rotation
        size = self.config.image_size
        focal = size / 2 / math.tan(math.radians(self.config.camera_fovy) / 2)
        depth = -local[..., 2]
        column = size / 2 + focal * local[..., 0] / depth
        row = size / 2 - focal * local[..., 1] / depth
        return np.stack((column, row), -1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Table-plane ``(x, y)`` of image points ``[..., 2]`` seen at a resting box's centre.

        The inverse of `project` for points at the height of a box lying on the table, as in
        ``"object_pixels"``: the metres that an error in pixels is worth there.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        size = self.config.image_size
        focal = size / 2 / math.tan(math.radians(self.config.camera_fovy) / 2)
        local = np.stack(
            (
                pixels[..., 0] - size / 2,
                size / 2 - pixels[..., 1],
                np.full(pixels.shape[:-1], -focal),
            ),
            -1,
        )
        rays = local @ self.data.cam_xmat[self._camera].reshape(3, 3).T
        origin = self.data.cam_xpos[self._camera]
        along = (_OBJECT_HALF_SIZE[2] - origin[2]) / rays[..., 2:]
        return (origin + along * rays)[..., :2]

    # ------------------------------------------------------------------ internals
    def _spread(
        self, region: TableRegion, rng: np.random.Generator, count: int | None = None
    ) -> np.ndarray:
        """Object positions inside ``region``, resampled until no two boxes overlap."""
        count = self.config.num_objects if count is None else count
        margin = math.hypot(*_OBJECT_HALF_SIZE[:2])
        for _ in range(1000):
            points = region.sample(rng, count, margin)
            gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + 10 * np.eye(count)
            if gaps.min() > 2 * margin:
                return points
        raise ValueError(f"FrankaSweepEnv: {count} objects do not fit apart in {region}.")

    def _place_objects(self, positions: np.ndarray, yaws: np.ndarray) -> None:
        for address, dof, xy, yaw in zip(
            self._objects, self._object_dofs, positions, yaws, strict=True
        ):
            self.data.qpos[address : address + 3] = (xy[0], xy[1], _OBJECT_HALF_SIZE[2])
            self.data.qpos[address + 3 : address + 7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
            self.data.qvel[dof : dof + 6] = 0.0

    def _clip_pose(self, pose: np.ndarray) -> np.ndarray:
        area = self.config.workspace
        return np.array(
            [
                np.clip(pose[0], area.x_min, area.x_max),
                np.clip(pose[1], area.y_min, area.y_max),
                np.clip(pose[2], -self.config.max_yaw, self.config.max_yaw),
            ]
        )

    @staticmethod
    def _check_vector(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
        array = np.asarray(value, dtype=np.float64)
        if array.shape != shape:
            raise ValueError(f"FrankaSweepEnv: {name} must have shape {shape}, got {array.shape}.")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"FrankaSweepEnv: {name} contains NaN or inf: {array}.")
        return array

    def _brush_pose(self) -> np.ndarray:
        xy = self.data.site_xpos[self._brush][:2]
        long_side = self.data.site_xmat[self._brush].reshape(3, 3)[:, 1]
        return np.array([xy[0], xy[1], math.atan2(-long_side[0], long_side[1])])

    def _object_positions(self) -> np.ndarray:
        return np.stack([self.data.qpos[a : a + 3] for a in self._objects])

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            size = self.config.image_size
            try:
                self._renderer = mujoco.Renderer(self.model, size, size)
            except mujoco.FatalError as error:
                raise RuntimeError(_render_failure_message()) from error
        self._renderer.update_scene(self.data, camera=self._camera, scene_option=self._scene_option)
        return self._renderer.render()

    def _observation(self) -> dict[str, np.ndarray]:
        objects = self._object_positions()
        observation = {
            "proprio": self._brush_pose().astype(np.float32),
            "object_positions": objects[:, :2].astype(np.float32),
            "object_pixels": self.project(objects).astype(np.float32),
        }
        if self.config.pixels:
            observation["pixels"] = self._render()
        return observation

    def _info(self) -> dict[str, Any]:
        pose = self._brush_pose()
        return {
            "tracking_error": float(np.linalg.norm(pose[:2] - self._target[:2])),
            "brush_height": float(self.data.site_xpos[self._brush][2]),
            "target_pose": self._target.copy(),
        }
