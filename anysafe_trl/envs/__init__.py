"""Environments: the Dubins car, the Franka sweep task (gymnasium) and imagination in a world model.

:class:`~anysafe_trl.envs.franka_sweep.FrankaSweepEnv` lives in :mod:`anysafe_trl.envs.franka_sweep`
(it imports MuJoCo); importing this package registers it with gymnasium as
``anysafe_trl/FrankaSweep-v0``.
"""

from anysafe_trl.envs.dubins import DubinsCarEnv, DubinsCarParams, dubins_step
from anysafe_trl.envs.imagination import LatentImaginationEnv
from anysafe_trl.envs.registration import FRANKA_SWEEP_ID, register_envs
from anysafe_trl.envs.rendering import DubinsCarSprite, render_dubins

register_envs()

__all__ = [
    "DubinsCarEnv",
    "DubinsCarParams",
    "DubinsCarSprite",
    "FRANKA_SWEEP_ID",
    "LatentImaginationEnv",
    "dubins_step",
    "render_dubins",
]
