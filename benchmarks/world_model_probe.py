"""Latent quality of a trained world model: an MLP probe from latents to the true state.

Run from the repository root after the recipe's world-model stage:
``python -m benchmarks.world_model_probe --run-dir runs/dubins-quick``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from anysafe_trl.data import OfflineDataset
from anysafe_trl.evaluation import probe_world_model
from anysafe_trl.tasks.dubins import dubins_probe_targets
from anysafe_trl.world_models import load_world_model


def main() -> None:
    """Fit the probe on train-split posteriors and print its scores on the test split."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--windows", type=int, default=1024)
    args = parser.parse_args()
    model = load_world_model(args.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    start = time.perf_counter()
    reports = probe_world_model(model, dataset, targets=dubins_probe_targets, windows=args.windows)
    print(f"probe of {args.run_dir / 'world_model.pt'} ({time.perf_counter() - start:.0f} s)")
    print(f"{'latent':<17} {'R^2':>7} {'position RMSE (m)':>18} {'count':>7}")
    for name, report in reports.items():
        print(f"{name:<17} {report.r2:>7.3f} {report.position_rmse:>18.3f} {report.count:>7}")


if __name__ == "__main__":
    main()
