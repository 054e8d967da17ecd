"""anysafe_trl: TorchRL components for runtime-adaptable latent safety filters."""

import os
from importlib.metadata import PackageNotFoundError, version

# MuJoCo picks its OpenGL backend when it is first imported, and importing torchrl.envs imports it:
# default to headless EGL before anything else can (an explicit MUJOCO_GL wins).
os.environ.setdefault("MUJOCO_GL", "egl")

try:
    __version__ = version("anysafe-trl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+source"

__all__ = ["__version__"]
