"""The MuJoCo scene: gymnasium-robotics' Franka arm with a brush, a table, boxes and a camera.

The arm and its meshes are gymnasium-robotics' Franka assets (``kitchen_franka/franka_assets``),
loaded into a scene of our own with `mujoco.MjSpec`.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from anysafe_trl.tasks.franka_sweep.config import (
    _ARM_JOINTS,
    _BRUSH_HALF_SIZE,
    _GEOM_GROUP,
    _IMAGE_SIZES,
    _OBJECT_COLOURS,
    _OBJECT_HALF_SIZE,
    FrankaSweepConfig,
    franka_assets_dir,
)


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
