"""Modules that carry the constraint: projector, margin, prototypes, networks and the filter."""

from anysafe_trl.modules.classifier import (
    FailureClassifier,
    load_failure_classifier,
    train_failure_classifier,
)
from anysafe_trl.modules.conditioned import (
    ConstraintConditionedMLP,
    make_constraint_actor,
    make_constraint_critic,
)
from anysafe_trl.modules.exported_step import (
    SafetyFilterStep,
    export_safety_filter,
    load_exported_filter,
)
from anysafe_trl.modules.imagined_value import ImaginedFallbackValue
from anysafe_trl.modules.projector import (
    CosineMargin,
    FailureProjector,
    OccupancyFeatures,
    nearest_object_distance,
    object_occupancy_similarity,
    position_kernel_similarity,
    similarity_margin,
)
from anysafe_trl.modules.projector_training import (
    ProjectorTrainingConfig,
    labelled_latents,
    labelled_rows,
    load_projector,
    pair_correlation,
    row_latents,
    train_projector,
)
from anysafe_trl.modules.prototypes import NearestPrototype, kmeans_prototypes
from anysafe_trl.modules.refined_actor import CriticRefinedActor
from anysafe_trl.modules.safety_filter import LeastRestrictiveFilter, latent_safety_filter

__all__ = [
    "ConstraintConditionedMLP",
    "CosineMargin",
    "CriticRefinedActor",
    "FailureClassifier",
    "FailureProjector",
    "ImaginedFallbackValue",
    "LeastRestrictiveFilter",
    "NearestPrototype",
    "OccupancyFeatures",
    "ProjectorTrainingConfig",
    "SafetyFilterStep",
    "export_safety_filter",
    "nearest_object_distance",
    "object_occupancy_similarity",
    "position_kernel_similarity",
    "kmeans_prototypes",
    "labelled_latents",
    "labelled_rows",
    "latent_safety_filter",
    "load_exported_filter",
    "load_projector",
    "make_constraint_actor",
    "make_constraint_critic",
    "pair_correlation",
    "row_latents",
    "similarity_margin",
    "load_failure_classifier",
    "train_failure_classifier",
    "train_projector",
]
