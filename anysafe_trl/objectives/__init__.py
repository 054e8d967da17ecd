"""Losses: the reach-avoid (safety) Bellman target for DDPG and TD3, and its training."""

from anysafe_trl.objectives.reach_avoid import (
    DiscountSchedule,
    ReachAvoidDDPGLoss,
    ReachAvoidTD0Estimator,
    ReachAvoidTD3Loss,
)
from anysafe_trl.objectives.reach_avoid_config import ReachAvoidTrainingConfig
from anysafe_trl.objectives.reach_avoid_training import check_reach_avoid_batch, train_reach_avoid
from anysafe_trl.objectives.safety_networks import SafetyNetworks, load_safety_networks

__all__ = [
    "DiscountSchedule",
    "ReachAvoidDDPGLoss",
    "ReachAvoidTD0Estimator",
    "ReachAvoidTD3Loss",
    "ReachAvoidTrainingConfig",
    "SafetyNetworks",
    "check_reach_avoid_batch",
    "load_safety_networks",
    "train_reach_avoid",
]
