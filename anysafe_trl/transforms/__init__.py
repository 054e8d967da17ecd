"""TorchRL transforms of the library: constraint relabelling."""

from anysafe_trl.transforms.relabel import ConstraintRelabel

__all__ = ["ConstraintRelabel"]
