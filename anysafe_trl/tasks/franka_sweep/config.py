"""The Franka sweep scene's fixed dimensions and its configuration."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anysafe_trl.tasks.franka_sweep.regions import TableRegion

__all__ = ["FrankaSweepConfig", "franka_assets_dir"]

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
class FrankaSweepConfig:
    """Scene, control and camera settings of [`FrankaSweepEnv`][].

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
