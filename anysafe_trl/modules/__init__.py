"""Modules that carry the constraint: failure projector, similarity margin, prototypes."""

from anysafe_trl.modules.conditioned import (
    ConstraintConditionedMLP,
    make_constraint_actor,
    make_constraint_critic,
)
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
from anysafe_trl.modules.prototypes import NearestPrototype, kmeans_prototypes

__all__ = [
    "ConstraintConditionedMLP",
    "CosineMargin",
    "FailureProjector",
    "NearestPrototype",
    "ProjectorTrainingConfig",
    "dubins_position_similarity",
    "kmeans_prototypes",
    "load_projector",
    "make_constraint_actor",
    "make_constraint_critic",
    "pair_correlation",
    "similarity_margin",
    "train_projector",
]
