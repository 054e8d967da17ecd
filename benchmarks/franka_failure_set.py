"""Is the Franka sweep's failure set loose because of its label, or because of the latent?

Run from the repository root after the recipe's calibrate stage:
``python -m benchmarks.franka_failure_set --run-dir runs/franka-sweep-quick``; recipe options
after ``--`` (``-- --env.camera-fovy 33``) describe a run made with them.

1. *The label itself.* The margin ``-object_occupancy_similarity`` of the boxes' true pixel
   centroids is calibrated exactly as the recipe calibrates the learned one (each calibration
   sweep gives the margin of one step with a box inside its region), then read along the
   evaluation's unfiltered positive validation sweeps: the share of the steps with every box
   more than 5 cm from the region that fall in the failure set, and the share of the steps
   with a box inside that do (recall). Each sweep's constraint is its region packed with the
   boxes (``constraint_observation``, seed 0). A perfect projector can do no better.
2. *The latent.* With an occupancy projector (the recipe's default), the error of the boxes'
   positions it predicts, in pixels of the image and in centimetres on the table (both
   unprojected at a resting box's height): quantiles over test posteriors, test single images
   and the held-out constraint scenes.
3. *The learned failure set.* The run's own margin and thresholds along the same unfiltered
   validation sweeps, tracked by the world model, against each sweep's constraint image: the
   far steps in the failure set and its recall inside, the figures the label bounds.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from anysafe_trl.calibration import conformal_threshold
from anysafe_trl.modules import load_projector, object_occupancy_similarity
from anysafe_trl.pipeline.cli import recipe_config
from anysafe_trl.tasks.franka_sweep import FrankaSweepEnv
from recipes.franka_sweep.config import PRESETS
from recipes.franka_sweep.evaluate import failure_set_shares, sweep_margins
from recipes.franka_sweep.pipeline import RECIPE
from recipes.franka_sweep.sweeps import plan_sweeps, unfiltered_replays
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
def position_errors(config, projector) -> dict[str, tuple[list[float], list[float]]]:
    """Quantiles (50, 90, 99%) of the predicted boxes' errors, by kind of latent.

    Returns:
        Per kind, the quantiles in pixels of the image and in centimetres on the table.
    """
    size = config.env.image_size
    run = RECIPE.artefacts(config)
    [test] = latent_rows(config, run, "test")
    single = test["single_image"]
    kinds = {
        "test posteriors": test[~single],
        "test single images": test[single],
        "held-out constraint scenes": scene_rows(config, run, "held_out"),
    }
    quantiles = torch.tensor([0.5, 0.9, 0.99])
    env = FrankaSweepEnv(config.env)
    env.reset(seed=0)
    errors = {}
    for name, rows in kinds.items():
        predicted = projector.layers(rows["latent"].float()).unflatten(-1, (-1, 2)) * size
        true = rows["label"].float().unflatten(-1, (-1, 2)) * size
        pixels = (predicted - true).norm(dim=-1).flatten()
        on_table = env.unproject(predicted.double().numpy()) - env.unproject(true.double().numpy())
        metres = torch.from_numpy(np.linalg.norm(on_table, axis=-1)).flatten().float()
        errors[name] = (
            pixels.quantile(quantiles).tolist(),
            (100 * metres).quantile(quantiles).tolist(),
        )
    env.close()
    return errors


@torch.no_grad()
def learned_failure_set(config) -> tuple[torch.Tensor, torch.Tensor, dict[float, float]]:
    """The run's margins and distances along the unfiltered validation sweeps, and its deltas."""
    run = RECIPE.artefacts(config)
    model, projector = run.world_model, run.projector
    deltas = {file.alpha: run.threshold(file).delta for file in run.calibrations}
    sweeps, _ = plan_sweeps(config, split="validation")
    replays, rollouts = unfiltered_replays(config, model, sweeps, "validation sweeps")
    return (*sweep_margins(model, projector, sweeps, replays, rollouts), deltas)


def main() -> None:
    """Print the label's own selectivity, the projector's position errors and the run's set."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/franka-sweep-quick"))
    parser.add_argument("options", nargs="*", help="the run's recipe options, after --")
    args = parser.parse_args()
    config = recipe_config(PRESETS, ["quick", "--run-dir", str(args.run_dir), *args.options])
    config = dataclasses.replace(config, progress=False)
    far = config.evaluation.far
    margin = LabelMargin(config.labels.bandwidth)
    deltas = label_thresholds(config, margin)
    margins, distances = label_along_sweeps(config, margin)
    print(
        f"label margin along the sweeps: {(distances > far).sum()} far steps, "
        f"{(distances <= 0).sum()} inside"
    )
    shares = failure_set_shares(torch.from_numpy(margins), torch.from_numpy(distances), deltas, far)
    for alpha, delta in deltas.items():
        print_shares(f"label, alpha {alpha}: delta {delta:.3f}", shares[str(alpha)])
    projector = load_projector(args.run_dir / "projector.pt")
    if projector.head is None:
        print("the run's projector is an MLP fitted to pairs: no predicted positions to measure")
    else:
        for name, (pixels, centimetres) in position_errors(config, projector).items():
            print(
                f"{name}: box position error {'/'.join(f'{q:.2f}' for q in pixels)} px, "
                f"{'/'.join(f'{q:.2f}' for q in centimetres)} cm (50/90/99%)"
            )
    margins, distances, deltas = learned_failure_set(config)
    shares = failure_set_shares(margins, distances, deltas, far)
    for alpha, delta in deltas.items():
        print_shares(f"the run's failure set, alpha {alpha}: delta {delta:.3f}", shares[str(alpha)])


def print_shares(name: str, shares: dict) -> None:
    """One line: far steps in the failure set and its recall on the steps with a box inside."""
    print(
        f"{name}; far steps in the failure set {shares['failure_set_while_far']:.3f}, "
        f"recall on steps with a box inside {shares['failure_set_inside']:.3f}"
    )


if __name__ == "__main__":
    main()
