"""Is the Franka sweep's failure set loose because of its label, or because of the latent?

Run from the repository root after the recipe's projector stage:
``python -m benchmarks.franka_failure_set --run-dir runs/franka-sweep-quick``.

1. *The label itself.* The margin ``-object_occupancy_similarity`` of the boxes' true pixel
   centroids is calibrated exactly as the recipe calibrates the learned one (each calibration
   sweep gives the margin of one step with a box inside its region), then read along the
   evaluation's unfiltered positive validation sweeps: the share of the steps with every box
   more than 5 cm from the region that fall in the failure set, and the share of the steps
   with a box inside that do (recall). Each sweep's constraint is its region packed with the
   boxes (``constraint_observation``, seed 0). A perfect projector can do no better.
2. *The latent.* With an occupancy projector (the recipe's default), the error of the boxes'
   positions it predicts, in pixels of the 64 x 64 image: quantiles over test posteriors,
   test single images and the held-out constraint scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from anysafe_trl.calibration import conformal_threshold
from anysafe_trl.modules import load_projector, object_occupancy_similarity
from anysafe_trl.tasks.franka_sweep import FrankaSweepEnv
from recipes.franka_sweep.config import PRESETS
from recipes.franka_sweep.evaluate import plan_sweeps
from recipes.franka_sweep.task import latent_rows, scene_rows

ALPHAS = (0.1, 0.01)


class LabelMargin(torch.nn.Module):
    """The margin of a perfect projector: minus the label of the true positions."""

    def __init__(self, bandwidth: float) -> None:
        super().__init__()
        self.bandwidth = bandwidth

    def forward(self, positions: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """Margins ``[..., 1]``."""
        label = object_occupancy_similarity(positions, constraint, bandwidth=self.bandwidth)
        return -label.unsqueeze(-1)


def label_traces(config, margin: LabelMargin, split: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per unfiltered positive sweep of ``split``: label margins and nearest-box distances.

    One entry per step at which the filter decides. Each sweep's constraint is its region
    packed with the boxes (``constraint_observation``, seed 0).
    """
    size = config.env.image_size
    sweeps, _ = plan_sweeps(config, split=split)
    env = FrankaSweepEnv(config.env)
    traces = []
    try:
        for sweep in sweeps:
            env.reset(**sweep.reset)
            packed = env.constraint_observation(sweep.region, seed=0)["object_pixels"]
            constraint = torch.from_numpy(packed).flatten().double() / size
            obs, _ = env.reset(**sweep.reset)
            margins, distances = [], []
            for action in sweep.actions:
                positions = torch.from_numpy(obs["object_pixels"]).flatten().double() / size
                margins.append(margin(positions, constraint).item())
                distances.append(sweep.region.distance(obs["object_positions"]).min())
                obs, *_ = env.step(action)
            traces.append((np.array(margins), np.array(distances)))
    finally:
        env.close()
    return traces


def label_thresholds(config, margin: LabelMargin) -> dict[float, float]:
    """``delta`` of the label margin at each alpha, calibrated like the recipe's.

    One step per calibration sweep, drawn uniformly among those with a box within
    ``calibration.eps`` of the region (`calibration_scores`).
    """
    generator = torch.Generator().manual_seed(config.calibration.seed)
    scores = []
    for margins, distances in label_traces(config, margin, "calibration"):
        failing = np.flatnonzero(distances <= config.calibration.eps)
        if len(failing):
            pick = failing[torch.randint(len(failing), (1,), generator=generator).item()]
            scores.append(margins[pick])
    scores = torch.tensor(scores)
    return {alpha: conformal_threshold(scores, alpha).item() for alpha in ALPHAS}


def label_along_sweeps(config, margin: LabelMargin) -> tuple[np.ndarray, np.ndarray]:
    """Label margins and nearest-box distances along the unfiltered validation sweeps."""
    traces = label_traces(config, margin, "validation")
    return tuple(np.concatenate(parts) for parts in zip(*traces, strict=True))


@torch.no_grad()
def position_errors(config, projector) -> dict[str, list[float]]:
    """Quantiles (50, 90, 99%) of the predicted boxes' pixel errors, by kind of latent."""
    size = config.env.image_size
    [test] = latent_rows(config, "test")
    single = test["single_image"]
    kinds = {
        "test posteriors": test[~single],
        "test single images": test[single],
        "held-out constraint scenes": scene_rows(config, "held_out"),
    }
    quantiles = torch.tensor([0.5, 0.9, 0.99])
    errors = {}
    for name, rows in kinds.items():
        predicted = projector.layers(rows["latent"].float()).unflatten(-1, (-1, 2))
        error = (predicted - rows["label"].float().unflatten(-1, (-1, 2))).norm(dim=-1) * size
        errors[name] = error.flatten().quantile(quantiles).tolist()
    return errors


def main() -> None:
    """Print the label's own selectivity and, for an occupancy projector, its position errors."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/franka-sweep-quick"))
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS["quick"][1], run_dir=args.run_dir)
    margin = LabelMargin(config.labels.bandwidth)
    deltas = label_thresholds(config, margin)
    margins, distances = label_along_sweeps(config, margin)
    far, inside = distances > config.evaluation.far, distances <= 0.0
    print(f"label margin along the sweeps: {far.sum()} far steps, {inside.sum()} inside")
    for alpha, delta in deltas.items():
        in_set = margins <= delta
        print(
            f"alpha {alpha}: delta {delta:.3f}; far steps in the failure set "
            f"{in_set[far].mean():.3f}, recall on steps with a box inside "
            f"{in_set[inside].mean():.3f}"
        )
    projector = load_projector(args.run_dir / "projector.pt")
    if projector.head is None:
        print("the run's projector is an MLP fitted to pairs: no predicted positions to measure")
        return
    for name, (median, q90, q99) in position_errors(config, projector).items():
        print(f"{name}: box position error {median:.2f} / {q90:.2f} / {q99:.2f} px (50/90/99%)")


if __name__ == "__main__":
    main()
