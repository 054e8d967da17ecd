"""Environments: imagination in a world model, and the library's gymnasium registrations.

Importing this package registers the Franka sweep task
([`FrankaSweepEnv`][anysafe_trl.tasks.franka_sweep.FrankaSweepEnv]) with gymnasium as
``anysafe_trl/FrankaSweep-v0``, without importing MuJoCo.
"""

from anysafe_trl.envs.imagination import LatentImaginationEnv
from anysafe_trl.envs.registration import FRANKA_SWEEP_ID, register_envs

register_envs()

__all__ = ["FRANKA_SWEEP_ID", "LatentImaginationEnv"]
