"""Moved to [`anysafe_trl.tasks.franka_sweep`][]; the names below still import from here."""

from anysafe_trl._moved import moved_to

__getattr__ = moved_to(
    __name__, "anysafe_trl.tasks.franka_sweep", ["SweepTowardPolicy", "sweep_toward"]
)
