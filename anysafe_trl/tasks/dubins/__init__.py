"""The Dubins car task: env, renderer, data collection, labels, ground truth and protocol."""

from anysafe_trl.tasks.dubins.data import collect_dubins_dataset, simulate_dubins_episodes
from anysafe_trl.tasks.dubins.env import DubinsCarEnv, DubinsCarParams, dubins_step
from anysafe_trl.tasks.dubins.euler_avoid_set import EulerAvoidSet
from anysafe_trl.tasks.dubins.ground_truth import AvoidGrid, AvoidSet, DubinsAvoidSet
from anysafe_trl.tasks.dubins.labels import (
    dubins_position_similarity,
    dubins_positions_within,
    dubins_probe_targets,
)
from anysafe_trl.tasks.dubins.oracle import GroundTruthFilter
from anysafe_trl.tasks.dubins.plots import heading_slice_states, plot_heading_slices
from anysafe_trl.tasks.dubins.protocol import (
    ConstantTurnPolicy,
    PursuitPolicy,
    sample_safe_starts,
)
from anysafe_trl.tasks.dubins.rendering import DubinsCarSprite, render_dubins
from anysafe_trl.tasks.dubins.rollouts import check_rollouts

__all__ = [
    "AvoidGrid",
    "AvoidSet",
    "ConstantTurnPolicy",
    "DubinsAvoidSet",
    "DubinsCarEnv",
    "DubinsCarParams",
    "DubinsCarSprite",
    "EulerAvoidSet",
    "GroundTruthFilter",
    "PursuitPolicy",
    "check_rollouts",
    "collect_dubins_dataset",
    "dubins_position_similarity",
    "dubins_positions_within",
    "dubins_probe_targets",
    "dubins_step",
    "heading_slice_states",
    "plot_heading_slices",
    "render_dubins",
    "sample_safe_starts",
    "simulate_dubins_episodes",
]
