"""The Franka sweep task: scene, IK, regions, the gymnasium env, a scripted sweeper and data.

Importing it imports MuJoCo (the ``franka`` extra). The env is registered with gymnasium as
``anysafe_trl/FrankaSweep-v0`` when [`anysafe_trl.envs`][] is imported.
"""

from anysafe_trl.tasks.franka_sweep.config import FrankaSweepConfig, franka_assets_dir
from anysafe_trl.tasks.franka_sweep.data import (
    collect_franka_sweep_dataset,
    merge_franka_sweep_shards,
)
from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.episodes import SweepEpisodeScript, simulate_sweep_episode
from anysafe_trl.tasks.franka_sweep.regions import TableRegion
from anysafe_trl.tasks.franka_sweep.scenes import (
    SWEEP_GOAL_AREA,
    random_region,
    render_constraint_scenes,
)
from anysafe_trl.tasks.franka_sweep.sweeper import (
    SweepTowardPolicy,
    sweep_action,
    sweep_progress,
    sweep_toward,
)

__all__ = [
    "SWEEP_GOAL_AREA",
    "FrankaSweepConfig",
    "FrankaSweepEnv",
    "SweepEpisodeScript",
    "SweepTowardPolicy",
    "TableRegion",
    "collect_franka_sweep_dataset",
    "franka_assets_dir",
    "merge_franka_sweep_shards",
    "random_region",
    "render_constraint_scenes",
    "simulate_sweep_episode",
    "sweep_action",
    "sweep_progress",
    "sweep_toward",
]
