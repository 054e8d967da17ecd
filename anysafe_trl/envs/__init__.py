"""Environments: the Dubins car benchmark."""

from anysafe_trl.envs.dubins import DubinsCarEnv, DubinsCarParams, dubins_step
from anysafe_trl.envs.rendering import DubinsCarSprite, render_dubins

__all__ = ["DubinsCarEnv", "DubinsCarParams", "DubinsCarSprite", "dubins_step", "render_dubins"]
