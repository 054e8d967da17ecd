"""Moved to [`anysafe_trl.tasks.franka_sweep`][]; the names below still import from here."""

from anysafe_trl._moved import moved_to

__getattr__ = moved_to(
    __name__,
    "anysafe_trl.tasks.franka_sweep",
    [
        "SWEEP_GOAL_AREA",
        "collect_franka_sweep_dataset",
        "random_region",
        "render_constraint_scenes",
        "simulate_sweep_episode",
    ],
)
