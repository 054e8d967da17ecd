"""Modules that carry the constraint: the failure projector and the similarity margin."""

from anysafe_trl.modules.projector import (
    CosineMargin,
    FailureProjector,
    dubins_position_similarity,
    similarity_margin,
)
from anysafe_trl.modules.projector_training import (
    ProjectorTrainingConfig,
    load_projector,
    pair_correlation,
    train_projector,
)

__all__ = [
    "CosineMargin",
    "FailureProjector",
    "ProjectorTrainingConfig",
    "dubins_position_similarity",
    "load_projector",
    "pair_correlation",
    "similarity_margin",
    "train_projector",
]
