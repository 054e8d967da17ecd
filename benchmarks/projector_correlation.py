"""How well the failure projector's cosines track the ground-truth similarity on held-out data.

Run from the repository root after the recipe's world-model stage:
``python -m benchmarks.projector_correlation --run-dir runs/dubins-quick``. Two projectors are
trained here: the recipe's, on posterior and single-image latents of the training split, and one
on posterior latents only; the raw-latent cosine (the no-projector ablation) is the baseline
measured in the same run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import (
    ProjectorTrainingConfig,
    labelled_latents,
    pair_correlation,
    train_projector,
)
from anysafe_trl.tasks.dubins import dubins_position_similarity
from anysafe_trl.world_models import load_world_model
from recipes.dubins import DubinsRecipeConfig

LABELS = {"similarity": dubins_position_similarity, "label_key": "state"}


def main() -> None:
    """Train the projectors and print pair correlations on the test split."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument(
        "--steps", type=int, default=DubinsRecipeConfig().projector.steps, help="the recipe's"
    )
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    start = time.perf_counter()
    train = labelled_latents(model, dataset["train"], label_key="state")
    test = labelled_latents(model, dataset["test"], label_key="state")
    print(f"latents in {time.perf_counter() - start:.0f} s")
    test_posterior, test_single = test[~test["single_image"]], test[test["single_image"]]
    config = ProjectorTrainingConfig(steps=args.steps)
    print("correlation of cos(P z_i, P z_j) with the label on test pairs (posterior / single):")
    for name, rows in (
        ("posterior + single-image latents (recipe)", train),
        ("posterior latents only", train[~train["single_image"]]),
    ):
        start = time.perf_counter()
        projector = train_projector(rows, config, **LABELS, progress=False)
        print(
            f"  trained on {name}: {pair_correlation(projector, test_posterior, **LABELS):.3f} / "
            f"{pair_correlation(projector, test_single, **LABELS):.3f} "
            f"({time.perf_counter() - start:.0f} s)"
        )
    identity = torch.nn.Identity()
    raw = [pair_correlation(identity, rows, **LABELS) for rows in (test_posterior, test_single)]
    print(f"  no projector (raw latents): {raw[0]:.3f} / {raw[1]:.3f}")


if __name__ == "__main__":
    main()
