"""Evaluation: filter metrics and the world-model probe, for any task."""

from anysafe_trl.evaluation.intervals import format_rate, rate_with_interval, wilson_interval
from anysafe_trl.evaluation.latent_probe import LatentProbeReport, probe_world_model
from anysafe_trl.evaluation.metrics import (
    SafetyConfusion,
    intervention_selectivity,
    kept_progress,
    rescue_rates,
    rollout_metrics,
)
from anysafe_trl.evaluation.switch_margin import (
    MarginTrial,
    SwitchMarginChoice,
    choose_switch_margin,
)

__all__ = [
    "LatentProbeReport",
    "MarginTrial",
    "SafetyConfusion",
    "SwitchMarginChoice",
    "choose_switch_margin",
    "format_rate",
    "intervention_selectivity",
    "kept_progress",
    "probe_world_model",
    "rate_with_interval",
    "rescue_rates",
    "rollout_metrics",
    "wilson_interval",
]
