"""How well the failure projector's cosines track the ground-truth similarity on held-out data.

Run from the repository root after the recipe's world-model stage:
``python -m benchmarks.projector_correlation --run-dir runs/dubins-quick``. The projector is
trained here on train-split posterior latents; the raw-latent cosine (the no-projector
ablation) is the baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import ProjectorTrainingConfig, pair_correlation, train_projector
from anysafe_trl.world_models import load_world_model


def main() -> None:
    """Train a projector and print pair correlations on the test split."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    start = time.perf_counter()
    train = model.observe_episodes(dataset["train"]).set("state", dataset["train"]["state"][:])
    test = model.observe_episodes(dataset["test"]).set("state", dataset["test"]["state"][:])
    with torch.no_grad():
        single = model.encode_single(dataset["test"].select("pixels", "proprio").to_tensordict())
    single["state"] = dataset["test"]["state"][:]
    latent_seconds = time.perf_counter() - start
    start = time.perf_counter()
    projector = train_projector(train, ProjectorTrainingConfig(steps=args.steps), progress=False)
    print(f"latents {latent_seconds:.0f} s, projector training {time.perf_counter() - start:.0f} s")
    print("correlation of cos(P z_i, P z_j) with the label on test pairs:")
    print(f"  posterior latents:     {pair_correlation(projector, test):.3f}")
    print(f"  encode_single latents: {pair_correlation(projector, single):.3f}")
    print(
        f"  raw posterior latents, no projector: {pair_correlation(torch.nn.Identity(), test):.3f}"
    )


if __name__ == "__main__":
    main()
