"""Do a Franka sweep world model's latents hold the boxes? An MLP probe to their pixel centroids.

Run from the repository root after the recipe's world-model stage:
``python -m benchmarks.franka_latent_probe --run-dir runs/franka-sweep-quick``. Targets are
every box's pixel centroid divided by the image size; the error column is the first box's
(normalised pixel units: 0.016 is one pixel at 64 x 64).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from anysafe_trl.data import OfflineDataset
from anysafe_trl.evaluation import probe_world_model
from anysafe_trl.world_models import load_world_model


def main() -> None:
    """Fit the probe on train-split posteriors and print its scores on the test split."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/franka-sweep-quick"))
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    size = model.config.image_size
    start = time.perf_counter()
    reports = probe_world_model(
        model,
        dataset,
        targets=lambda pixels: pixels.flatten(-2) / size,
        target_key="object_pixels",
        prior_steps=(1, 5, 10),
        observed=8,
    )
    print(f"probe of {args.run_dir / 'world_model.pt'} ({time.perf_counter() - start:.0f} s)")
    print(f"{'latent':<17} {'R^2':>7} {'first box error':>16} {'count':>7}")
    for name, report in reports.items():
        print(f"{name:<17} {report.r2:>7.3f} {report.position_rmse:>16.3f} {report.count:>7}")


if __name__ == "__main__":
    main()
