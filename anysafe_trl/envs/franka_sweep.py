"""The Franka sweep task: a Franka Panda sweeping small objects across a table, on MuJoCo.

The arm and its meshes are gymnasium-robotics' Franka assets (``kitchen_franka/franka_assets``),
loaded into a scene of our own with :class:`mujoco.MjSpec`: a table, a flat brush on the last
link and a few free boxes. The policy moves the brush in the table plane; inverse kinematics turns
that into joint targets for the arm's position actuators.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from anysafe_trl.envs.registration import FRANKA_SWEEP_ID

__all__ = [
    "FRANKA_SWEEP_ID",
    "FrankaSweepConfig",
    "FrankaSweepEnv",
    "TableRegion",
    "franka_assets_dir",
]


_ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
# Joint angles with the brush at the workspace's centre (0.5, 0), yaw 0, on the table: the IK's
# start at reset and its null-space pull (joint 6 is offset by -pi/2 in these assets).
_HOME_POSTURE = np.array([0.0, 0.176, 0.0, -2.4, 0.0, 1.006, 0.0])
_OBJECT_HALF_SIZE = (0.025, 0.025, 0.012)
_OBJECT_COLOURS = (
    (0.85, 0.15, 0.15, 1.0),
    (0.15, 0.65, 0.2, 1.0),
    (0.15, 0.3, 0.85, 1.0),
    (0.9, 0.75, 0.1, 1.0),
    (0.7, 0.2, 0.75, 1.0),
)
_BRUSH_HALF_SIZE = (0.012, 0.07, 0.018)
# Height of the brush head's centre: its bottom 3 mm above the table.
_BRUSH_HEIGHT = _BRUSH_HALF_SIZE[2] + 0.003
_IMAGE_SIZES = (64, 128, 224)
_GEOM_GROUP = 1  # our geoms; the Panda's collision meshes are in group 3, its visual ones in 0


def franka_assets_dir() -> Path:
    """The folder of gymnasium-robotics' Franka assets (``chain.xml``, ``assets.xml``, meshes).

    Found without importing gymnasium-robotics (its import prints unrelated warnings).

    Raises:
        FileNotFoundError: gymnasium-robotics is not installed or lacks the assets.

    Examples:
        >>> sorted(p.name for p in franka_assets_dir().glob("*.xml"))[:3]
        ['actuator.xml', 'assets.xml', 'basic_scene.xml']
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "franka_assets_dir: gymnasium-robotics is not installed "
            "(pip install 'anysafe-trl[franka]')."
        )
    folder = Path(spec.submodule_search_locations[0]) / "envs/assets/kitchen_franka/franka_assets"
    for name in ("chain.xml", "assets.xml", "actuator.xml"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"franka_assets_dir: {folder / name} is missing.")
    return folder


@dataclass(frozen=True)
class TableRegion:
    """An axis-aligned rectangle on the table, in metres in the robot base frame.

    Args:
        x_min: lower x bound (away from the robot is +x).
        x_max: upper x bound.
        y_min: lower y bound.
        y_max: upper y bound.

    Examples:
        >>> import numpy as np
        >>> corner = TableRegion(0.55, 0.7, 0.1, 0.3)
        >>> corner.contains(np.array([[0.6, 0.2], [0.5, 0.2]]))
        array([ True, False])
        >>> corner.distance(np.array([0.5, 0.2])).round(3)
        np.float64(0.05)
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError(f"TableRegion: need x_min < x_max and y_min < y_max, got {self}.")

    @property
    def centre(self) -> np.ndarray:
        """The rectangle's centre ``(x, y)``."""
        return np.array([(self.x_min + self.x_max) / 2, (self.y_min + self.y_max) / 2])

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Whether points ``[..., 2]`` lie inside (boundary included)."""
        xy = np.asarray(xy)
        return (
            (xy[..., 0] >= self.x_min)
            & (xy[..., 0] <= self.x_max)
            & (xy[..., 1] >= self.y_min)
            & (xy[..., 1] <= self.y_max)
        )

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Euclidean distance of points ``[..., 2]`` to the rectangle (0 inside)."""
        xy = np.asarray(xy)
        dx = np.maximum(np.maximum(self.x_min - xy[..., 0], xy[..., 0] - self.x_max), 0.0)
        dy = np.maximum(np.maximum(self.y_min - xy[..., 1], xy[..., 1] - self.y_max), 0.0)
        return np.hypot(dx, dy)

    def sample(self, rng: np.random.Generator, count: int, margin: float = 0.0) -> np.ndarray:
        """``count`` uniform points ``[count, 2]`` at least ``margin`` inside the boundary."""
        low = np.array([self.x_min + margin, self.y_min + margin])
        high = np.array([self.x_max - margin, self.y_max - margin])
        if np.any(low >= high):
            raise ValueError(f"TableRegion.sample: margin {margin} leaves no room in {self}.")
        return rng.uniform(low, high, size=(count, 2))


@dataclass(frozen=True)
class FrankaSweepConfig:
    """Scene, control and camera settings of :class:`FrankaSweepEnv`.

    Args:
        num_objects: free boxes on the table (3 to 5).
        image_size: side of the square RGB observation (64, 128 or 224).
        control_dt: seconds per env step (0.08: 12.5 Hz).
        physics_dt: MuJoCo time step; ``control_dt`` must be a multiple of it.
        step_size: brush displacement ``(dx, dy, dyaw)`` in metres and radians at action 1.
        workspace: where the brush may go; targets are clipped to it.
        max_yaw: the brush's yaw target is clipped to ``[-max_yaw, max_yaw]``.
        object_area: where reset places the objects.
        start_area: where reset places the brush (yaw uniform in ``[-0.5, 0.5]``).
        camera_position: the fixed third-person camera's position.
        camera_target: the point it looks at.
        camera_fovy: its vertical field of view in degrees.
        ik_iterations: damped-least-squares iterations per step (warm-started).
        pixels: render ``"pixels"`` at every step; ``False`` drops them from the observations
            (state-only use, such as privileged baselines).

    Examples:
        >>> FrankaSweepConfig(num_objects=5, image_size=128).substeps
        16
        >>> FrankaSweepConfig(num_objects=7)
        Traceback (most recent call last):
        ...
        ValueError: FrankaSweepConfig: num_objects must be in 3..5, got 7.
    """

    num_objects: int = 4
    image_size: int = 64
    control_dt: float = 0.08
    physics_dt: float = 0.005
    step_size: tuple[float, float, float] = (0.02, 0.02, 0.1)
    workspace: TableRegion = TableRegion(0.30, 0.70, -0.30, 0.30)
    max_yaw: float = math.pi / 2
    object_area: TableRegion = TableRegion(0.45, 0.65, -0.22, 0.22)
    start_area: TableRegion = TableRegion(0.32, 0.38, -0.2, 0.2)
    camera_position: tuple[float, float, float] = (0.95, -0.25, 0.7)
    camera_target: tuple[float, float, float] = (0.52, 0.0, 0.0)
    camera_fovy: float = 50.0
    ik_iterations: int = 8
    pixels: bool = True

    def __post_init__(self) -> None:
        if not 3 <= self.num_objects <= len(_OBJECT_COLOURS):
            raise ValueError(
                f"FrankaSweepConfig: num_objects must be in 3..{len(_OBJECT_COLOURS)}, "
                f"got {self.num_objects}."
            )
        if self.image_size not in _IMAGE_SIZES:
            raise ValueError(
                f"FrankaSweepConfig: image_size must be one of {_IMAGE_SIZES}, "
                f"got {self.image_size}."
            )
        if not (self.physics_dt > 0 and self.control_dt >= self.physics_dt):
            raise ValueError(
                "FrankaSweepConfig: need 0 < physics_dt <= control_dt, got "
                f"physics_dt={self.physics_dt}, control_dt={self.control_dt}."
            )
        if abs(self.substeps * self.physics_dt - self.control_dt) > 1e-9:
            raise ValueError(
                f"FrankaSweepConfig: control_dt ({self.control_dt}) must be a multiple of "
                f"physics_dt ({self.physics_dt})."
            )
        if len(self.step_size) != 3 or min(self.step_size) <= 0:
            raise ValueError(
                f"FrankaSweepConfig: step_size must be 3 positive numbers, got {self.step_size}."
            )
        if not 0 < self.max_yaw <= math.pi / 2:
            raise ValueError(
                f"FrankaSweepConfig: max_yaw must be in (0, pi/2], got {self.max_yaw}."
            )
        if self.ik_iterations < 1:
            raise ValueError(
                f"FrankaSweepConfig: ik_iterations must be >= 1, got {self.ik_iterations}."
            )

    @property
    def substeps(self) -> int:
        """Physics steps per env step."""
        return round(self.control_dt / self.physics_dt)


def _build_model(config: FrankaSweepConfig) -> mujoco.MjModel:
    assets = franka_assets_dir()
    wrapper = f"""
    <mujoco model="franka_sweep">
      <include file="{assets / "assets.xml"}"/>
      <compiler angle="radian" meshdir="{assets / "meshes"}"/>
      <include file="{assets / "actuator.xml"}"/>
      <worldbody>
        <body name="robot_base"><include file="{assets / "chain.xml"}"/></body>
      </worldbody>
    </mujoco>"""
    spec = mujoco.MjSpec.from_string(wrapper)
    spec.option.timestep = config.physics_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = max(_IMAGE_SIZES)
    spec.visual.global_.offheight = max(_IMAGE_SIZES)
    for body in spec.bodies:
        if body.name.startswith("panda0_"):
            body.gravcomp = 1.0
    # The fingers' 26 collision primitives cost 90% of a frame and sit above the brush head,
    # out of reach of the boxes: drop them, and draw the fingers' light meshes instead.
    for finger in ("panda0_leftfinger", "panda0_rightfinger"):
        for geom in list(spec.body(finger).geoms):
            if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
                geom.group = _GEOM_GROUP
            else:
                spec.delete(geom)
    world = spec.worldbody
    world.add_light(
        pos=[0.5, 0.0, 2.0],
        dir=[0.0, 0.0, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        castshadow=0,
    )
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.55, 0.6, 0.02],
        pos=[0.5, 0.0, -0.02],
        rgba=[0.55, 0.45, 0.35, 1.0],
        group=_GEOM_GROUP,
    )
    link7 = spec.body("panda0_link7")
    # The "end_effector" site's frame turned by pi about the tool axis: yaw 0 is joint 7 at 0.
    tool_quat = [math.cos(3 * math.pi / 8), 0.0, 0.0, math.sin(3 * math.pi / 8)]
    brush_depth = 0.21 + 0.10  # hand site plus the handle
    link7.add_geom(
        name="brush_handle",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0, 0, 0.2, 0, 0, brush_depth],
        size=[0.01, 0, 0],
        contype=0,
        conaffinity=0,
        mass=0.05,
        rgba=[0.2, 0.2, 0.2, 1.0],
        group=_GEOM_GROUP,
    )
    link7.add_geom(
        name="brush_head",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(_BRUSH_HALF_SIZE),
        pos=[0, 0, brush_depth + _BRUSH_HALF_SIZE[2]],
        quat=tool_quat,
        mass=0.1,
        friction=[0.3, 0.005, 0.0001],
        rgba=[0.1, 0.1, 0.1, 1.0],
        group=_GEOM_GROUP,
    )
    link7.add_site(name="brush", pos=[0, 0, brush_depth + _BRUSH_HALF_SIZE[2]], quat=tool_quat)
    for index in range(config.num_objects):
        body = world.add_body(name=f"object{index}", pos=[0.5, 0.0, _OBJECT_HALF_SIZE[2]])
        body.add_freejoint(name=f"object{index}")
        body.add_geom(
            name=f"object{index}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(_OBJECT_HALF_SIZE),
            mass=0.03,
            friction=[0.4, 0.005, 0.0001],
            rgba=list(_OBJECT_COLOURS[index]),
            group=_GEOM_GROUP,
        )
    world.add_camera(
        name="third_person",
        pos=list(config.camera_position),
        quat=_look_at_quat(np.array(config.camera_position), np.array(config.camera_target)),
        fovy=config.camera_fovy,
    )
    model = spec.compile()
    # The kitchen's joint damping caps joint speed near 0.9 rad/s: the brush would lag and lift.
    for name, damping in zip(_ARM_JOINTS, (30, 30, 30, 30, 4, 4, 4), strict=True):
        model.dof_damping[model.joint(name).dofadr[0]] = damping
    return model


def _render_failure_message() -> str:
    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", "") or "glfw (the default)"
    return (
        f"FrankaSweepEnv: MuJoCo could not create an OpenGL context with MUJOCO_GL={chosen!r}, "
        "the value when mujoco was first imported. Rendering here is headless: set "
        "MUJOCO_GL=egl (apt-get install libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa (apt-get "
        "install libosmesa6) in the environment, or import anysafe_trl before torchrl.envs or "
        "mujoco (it defaults MUJOCO_GL to egl)."
    )


def _look_at_quat(position: np.ndarray, target: np.ndarray) -> list[float]:
    """Orientation of a camera at ``position`` looking at ``target`` (MuJoCo: along -z, y up)."""
    backward = position - target
    backward /= np.linalg.norm(backward)
    right = np.cross([0.0, 0.0, 1.0], backward)
    right /= np.linalg.norm(right)
    up = np.cross(backward, right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack((right, up, backward), 1).flatten())
    return quat.tolist()


def _brush_quat(yaw: float) -> np.ndarray:
    """Brush orientation for a yaw: head pointing down, long side along ``(-sin, cos)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    matrix = np.array([[-c, -s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, matrix.flatten())
    return quat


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


class _BrushIK:
    """Damped-least-squares inverse kinematics of the brush site on a scratch ``MjData``."""

    def __init__(self, model: mujoco.MjModel, iterations: int, damping: float = 1e-3) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.iterations = iterations
        self.damping = damping
        self.site = model.site("brush").id
        self.qpos = np.array([model.joint(name).qposadr[0] for name in _ARM_JOINTS])
        self.dofs = np.array([model.joint(name).dofadr[0] for name in _ARM_JOINTS])
        self.low = np.array([model.joint(name).range[0] for name in _ARM_JOINTS])
        self.high = np.array([model.joint(name).range[1] for name in _ARM_JOINTS])
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def solve(self, pose: np.ndarray, start: np.ndarray, iterations: int | None = None):
        """Joint angles that put the brush at ``pose = (x, y, yaw)``, starting from ``start``."""
        position = np.array([pose[0], pose[1], _BRUSH_HEIGHT])
        target_quat = _brush_quat(float(pose[2]))
        joints = start.copy()
        error = np.zeros(6)
        site_quat, inverse, difference = np.zeros(4), np.zeros(4), np.zeros(4)
        for _ in range(iterations or self.iterations):
            self.data.qpos[self.qpos] = joints
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)
            error[:3] = position - self.data.site_xpos[self.site]
            mujoco.mju_mat2Quat(site_quat, self.data.site_xmat[self.site])
            mujoco.mju_negQuat(inverse, site_quat)
            mujoco.mju_mulQuat(difference, target_quat, inverse)
            mujoco.mju_quat2Vel(error[3:], difference, 1.0)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jacobian = np.concatenate((self._jacp, self._jacr))[:, self.dofs]
            gram = jacobian @ jacobian.T + self.damping * np.eye(6)
            step = jacobian.T @ np.linalg.solve(gram, error)
            step *= min(1.0, 0.2 / max(np.abs(step).max(), 1e-12))  # at most 0.2 rad a joint
            nullspace = np.eye(7) - jacobian.T @ np.linalg.solve(gram, jacobian)
            step += nullspace @ (0.1 * (_HOME_POSTURE - joints))
            joints = np.clip(joints + step, self.low, self.high)
        return joints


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
        **overrides: fields of :class:`FrankaSweepConfig`.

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

        The ``"pixels"`` of :meth:`constraint_observation`; see there for the arguments.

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
