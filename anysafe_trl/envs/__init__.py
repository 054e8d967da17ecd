"""Environments: the Dubins car benchmark and imagination in a world model."""

from anysafe_trl.envs.dubins import DubinsCarEnv, DubinsCarParams, dubins_step
from anysafe_trl.envs.imagination import LatentImaginationEnv
from anysafe_trl.envs.rendering import DubinsCarSprite, render_dubins

__all__ = [
    "DubinsCarEnv",
    "DubinsCarParams",
    "DubinsCarSprite",
    "LatentImaginationEnv",
    "dubins_step",
    "render_dubins",
]
