"""Coverage of conformally calibrated failure sets on a disjoint test split.

Run from the repository root after the recipe's world-model stage:
``python -m benchmarks.calibration_coverage --run-dir runs/dubins-quick``. The run's projector
is used (trained on train-split posterior and single-image latents), ``delta`` is calibrated on
similar pairs of the calibration split's latents of both kinds, and the recall of the failure
set (similar pairs with ``l <= delta``) is measured on similar pairs of the test split, with a
95% Clopper-Pearson interval.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from scipy.stats import beta

from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import (
    CosineMargin,
    dubins_positions_within,
    labelled_latents,
    load_projector,
)
from anysafe_trl.world_models import load_world_model


def clopper_pearson(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    tail = (1 - level) / 2
    low = beta.ppf(tail, successes, trials - successes + 1) if successes else 0.0
    high = beta.ppf(1 - tail, successes + 1, trials - successes) if successes < trials else 1.0
    return float(low), float(high)


def main() -> None:
    """Print delta and test recall for each alpha and eps."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--pairs", type=int, default=3000, help="calibration pairs")
    parser.add_argument("--test-pairs", type=int, default=20000)
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.05, 0.01, 0.005])
    parser.add_argument("--eps", type=float, nargs="+", default=[0.3, 0.4, 0.5])
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    rows = {
        split: labelled_latents(model, dataset[split], label_key="state")
        for split in ("calibration", "test")
    }
    margin = CosineMargin(load_projector(args.run_dir / "projector.pt"))
    header = ("eps", "alpha", "delta", "test recall", "95% interval", "1 - alpha")
    print("{:>4} {:>6} {:>8} {:>12} {:>18} {:>9}".format(*header))
    for eps in args.eps:
        near = {"similar": dubins_positions_within(eps), "label_key": "state"}
        calibration = similar_pair_scores(
            rows["calibration"], margin, eps=eps, num_pairs=args.pairs, **near
        )
        test = similar_pair_scores(
            rows["test"], margin, eps=eps, num_pairs=args.test_pairs, seed=1, **near
        )
        for alpha in args.alphas:
            result = CalibrationResult.fit(
                calibration, alpha=alpha, eps=eps, split="calibration", projector="the run's"
            )
            covered = int((test <= result.delta).sum())
            low, high = clopper_pearson(covered, len(test))
            print(
                f"{eps:>4} {alpha:>6} {result.delta:>8.4f} {covered / len(test):>12.4f} "
                f"{f'[{low:.4f}, {high:.4f}]':>18} {1 - alpha:>9.3f}"
            )


if __name__ == "__main__":
    main()
