"""Evaluation of the Dubins benchmark: ground truth, closed-loop checks, metrics and figures."""

from anysafe_trl.evaluation.ground_truth import AvoidGrid, DubinsAvoidSet
from anysafe_trl.evaluation.latent_probe import (
    LatentProbeReport,
    dubins_probe_targets,
    probe_world_model,
)
from anysafe_trl.evaluation.metrics import SafetyConfusion, rollout_metrics
from anysafe_trl.evaluation.plots import heading_slice_states, plot_heading_slices
from anysafe_trl.evaluation.protocol import PursuitPolicy, sample_safe_starts
from anysafe_trl.evaluation.rollouts import check_rollouts

__all__ = [
    "AvoidGrid",
    "DubinsAvoidSet",
    "LatentProbeReport",
    "PursuitPolicy",
    "SafetyConfusion",
    "check_rollouts",
    "dubins_probe_targets",
    "heading_slice_states",
    "plot_heading_slices",
    "probe_world_model",
    "rollout_metrics",
    "sample_safe_starts",
]
