"""Test-session set-up shared by the test suite and the doctests."""

import os

# MuJoCo picks its OpenGL backend at its first import, which a test module may trigger (through
# torchrl.envs) before anysafe_trl sets its headless default.
os.environ.setdefault("MUJOCO_GL", "egl")
