"""TorchRL transforms of the library: constraint relabelling and closed-loop latent tracking."""

from anysafe_trl.transforms.latent_tracker import LatentTracker
from anysafe_trl.transforms.relabel import ConstraintRelabel

__all__ = ["ConstraintRelabel", "LatentTracker"]
