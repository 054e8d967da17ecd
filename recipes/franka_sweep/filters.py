"""The filters of the Franka sweep recipe: AnySafe and one fixed (LatentSafe) filter per region."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anysafe_trl.data import OfflineDataset
from anysafe_trl.pipeline import FilterVariant, bank_rows
from recipes.franka_sweep.config import FIXED_REGIONS, FrankaSweepRecipeConfig


@dataclass(frozen=True)
class SweepFilter(FilterVariant):
    """A Franka sweep filter: AnySafe, or a fixed filter that knows one region only.

    Args:
        name: the filter's name (``"anysafe"`` or ``"fixed<k>"``).
        calibrated: whether its failure set is the calibrated threshold (else the sign).
        imagined: whether it trains in imagination (every Franka filter does).
        latent_key: the key its networks read the state from.
        region: the index in ``FIXED_REGIONS`` of a fixed filter's region; ``None`` for AnySafe.

    Examples:
        >>> from recipes.franka_sweep.config import PRESETS
        >>> [f.name for f in sweep_filters(PRESETS["smoke"][1])]
        ['anysafe', 'fixed0', 'fixed1', 'fixed2']
    """

    region: int | None = None


def sweep_filters(config: FrankaSweepRecipeConfig) -> list[SweepFilter]:
    """The filters to train: AnySafe, then one fixed filter per region if configured."""
    fixed = [
        SweepFilter(f"fixed{k}", calibrated=False, region=k) for k in range(len(FIXED_REGIONS))
    ]
    return [SweepFilter("anysafe"), *(fixed if config.filter.fixed else [])]


def calibration_name(alpha: float) -> str:
    """File name of the threshold calibrated at ``alpha``."""
    return f"calibration-alpha{alpha}.pt"


def constraint_rows(config: FrankaSweepRecipeConfig, dataset: OfflineDataset) -> torch.Tensor:
    """Indices of the training images whose latents are the constraint bank (seeded, sorted).

    Every image is a possible constraint; the first one is the fixed filters' constant
    constraint input.
    """
    return bank_rows(config.filter, dataset["train"].shape[0])
