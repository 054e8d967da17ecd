"""Inverse kinematics of the brush: a pose in the table plane to the arm's joint targets."""

from __future__ import annotations

import mujoco
import numpy as np

from anysafe_trl.tasks.franka_sweep.config import _ARM_JOINTS, _BRUSH_HEIGHT, _HOME_POSTURE
from anysafe_trl.tasks.franka_sweep.scene import _brush_quat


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
