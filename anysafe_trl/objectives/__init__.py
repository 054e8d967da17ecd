"""Losses: the reach-avoid (safety) Bellman target for DDPG and TD3."""

from anysafe_trl.objectives.reach_avoid import (
    DiscountSchedule,
    ReachAvoidDDPGLoss,
    ReachAvoidTD0Estimator,
)

__all__ = ["DiscountSchedule", "ReachAvoidDDPGLoss", "ReachAvoidTD0Estimator"]
