"""Coverage of conformally calibrated failure sets on a disjoint test split.

Run from the repository root after the recipe's projector stage:
``python -m benchmarks.calibration_coverage --run-dir runs/dubins-quick``. The run's projector
is used (trained on train-split posterior and single-image latents). ``delta`` is calibrated,
as the recipe does, on disjoint similar pairs of the calibration split (one image per episode,
latents of both kinds) whose constraint is a car in the constraint box ``[-0.5, 0.5]^2``, for
several seeds of the draw, and again with any image allowed as the constraint. The recall of
the failure set (similar pairs with ``l <= delta``) is measured on disjoint similar pairs of
the test split whose constraint is in the box, the runtime question (each image once: its 100
episodes are too few for one image each), with a 95% Clopper-Pearson interval.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from scipy.stats import beta

from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import CosineMargin, labelled_latents, load_projector
from anysafe_trl.tasks.dubins import dubins_positions_within
from anysafe_trl.world_models import load_world_model


def clopper_pearson(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    tail = (1 - level) / 2
    low = beta.ppf(tail, successes, trials - successes + 1) if successes else 0.0
    high = beta.ppf(1 - tail, successes + 1, trials - successes) if successes < trials else 1.0
    return float(low), float(high)


def main() -> None:
    """Print delta and test recall for each eps, alpha and seed."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--pairs", type=int, default=750, help="calibration pairs")
    parser.add_argument("--test-pairs", type=int, default=450)
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.01, 0.005])
    parser.add_argument("--eps", type=float, nargs="+", default=[0.3, 0.4, 0.5])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--box", type=float, default=0.5, help="constraint box half width")
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    rows = {
        split: labelled_latents(model, dataset[split], label_key="state")
        for split in ("calibration", "test")
    }
    in_box = {split: (rows[split]["state"][:, :2].abs() <= args.box).all(-1) for split in rows}
    margin = CosineMargin(load_projector(args.run_dir / "projector.pt"))
    header = (
        "constraint",
        "eps",
        "alpha",
        "seed",
        "delta",
        "test recall",
        "95% interval",
        "1-alpha",
    )
    print("{:>10} {:>4} {:>6} {:>4} {:>8} {:>12} {:>18} {:>8}".format(*header))
    for eps in args.eps:
        near = {"similar": dubins_positions_within(eps), "label_key": "state"}
        test = similar_pair_scores(
            rows["test"],
            margin,
            eps=eps,
            num_pairs=args.test_pairs,
            group_key="image",
            constraint_mask=in_box["test"],
            seed=1000,
            **near,
        )
        for mode, seed in [("box", seed) for seed in args.seeds] + [("any", args.seeds[0])]:
            calibration = similar_pair_scores(
                rows["calibration"],
                margin,
                eps=eps,
                num_pairs=args.pairs,
                constraint_mask=in_box["calibration"] if mode == "box" else None,
                seed=seed,
                **near,
            )
            top = calibration.sort(descending=True).values[:5]
            for alpha in args.alphas:
                result = CalibrationResult.fit(
                    calibration, alpha=alpha, eps=eps, split="calibration", projector="run's"
                )
                covered = int((test <= result.delta).sum())
                low, high = clopper_pearson(covered, len(test))
                print(
                    f"{mode:>10} {eps:>4} {alpha:>6} {seed:>4} {result.delta:>8.4f} "
                    f"{covered / len(test):>12.4f} {f'[{low:.4f}, {high:.4f}]':>18} "
                    f"{1 - alpha:>8.3f}"
                )
            print(
                f"{'':>10} five largest calibration scores: {torch.round(top, decimals=3).tolist()}"
            )


if __name__ == "__main__":
    main()
