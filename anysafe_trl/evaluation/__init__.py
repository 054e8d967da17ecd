"""Evaluation: the Dubins ground truth and closed-loop checks, filter metrics, figures."""

from anysafe_trl.evaluation.ground_truth import AvoidGrid, AvoidSet, DubinsAvoidSet, EulerAvoidSet
from anysafe_trl.evaluation.latent_probe import (
    LatentProbeReport,
    dubins_probe_targets,
    probe_world_model,
)
from anysafe_trl.evaluation.metrics import (
    SafetyConfusion,
    intervention_selectivity,
    kept_displacement,
    rescue_rate,
    rollout_metrics,
)
from anysafe_trl.evaluation.plots import heading_slice_states, plot_heading_slices
from anysafe_trl.evaluation.protocol import (
    ConstantTurnPolicy,
    PursuitPolicy,
    sample_safe_starts,
)
from anysafe_trl.evaluation.rollouts import check_rollouts

__all__ = [
    "AvoidGrid",
    "AvoidSet",
    "ConstantTurnPolicy",
    "DubinsAvoidSet",
    "EulerAvoidSet",
    "LatentProbeReport",
    "PursuitPolicy",
    "SafetyConfusion",
    "check_rollouts",
    "dubins_probe_targets",
    "heading_slice_states",
    "intervention_selectivity",
    "kept_displacement",
    "plot_heading_slices",
    "probe_world_model",
    "rescue_rate",
    "rollout_metrics",
    "sample_safe_starts",
]
