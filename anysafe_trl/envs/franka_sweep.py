"""Moved to [`anysafe_trl.tasks.franka_sweep`][]; the names below still import from here."""

from anysafe_trl._moved import moved_to
from anysafe_trl.envs.registration import FRANKA_SWEEP_ID

__all__ = ["FRANKA_SWEEP_ID"]

__getattr__ = moved_to(
    __name__,
    "anysafe_trl.tasks.franka_sweep",
    ["FrankaSweepConfig", "FrankaSweepEnv", "TableRegion", "franka_assets_dir"],
)
