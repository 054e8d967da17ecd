"""Draw the figures of the documentation: ``python docs/make_figures.py``."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from anysafe_trl.tasks.dubins import DubinsAvoidSet, DubinsCarEnv, plot_heading_slices
from anysafe_trl.tasks.franka_sweep import FrankaSweepEnv, TableRegion  # noqa: E402

ASSETS = Path(__file__).parent / "assets"


def dubins_frames() -> None:
    """Four frames of one random-turn episode, at 64 and 128 pixels."""
    figure, axes = plt.subplots(2, 4, figsize=(8, 4.3))
    for row, size in enumerate((64, 128)):
        env = DubinsCarEnv(num_envs=1, image_size=size, seed=4)
        torch.manual_seed(0)
        rollout = env.rollout(24)
        for col, step in enumerate((0, 8, 16, 23)):
            axes[row, col].imshow(rollout["pixels"][0, step].permute(1, 2, 0).numpy())
            axes[row, col].set_title(f"{size} px, step {step}", fontsize=9)
            axes[row, col].set_xticks([])
            axes[row, col].set_yticks([])
    figure.tight_layout()
    figure.savefig(ASSETS / "dubins_frames.png", dpi=90)


def dubins_ground_truth() -> None:
    """The ground-truth unsafe set of a disk of radius 0.5 at three headings."""
    truth = DubinsAvoidSet.solve(0.5)
    plot_heading_slices(truth, (0.2, -0.1), path=ASSETS / "dubins_ground_truth.png")


def franka_sweep_scene() -> None:
    """The Franka sweep scene at 224 and 64 pixels, and a constraint image of one region."""
    env = FrankaSweepEnv(image_size=224)
    obs, _ = env.reset(seed=0)
    small = FrankaSweepEnv(image_size=64)
    small_obs, _ = small.reset(seed=0)
    panels = [
        ("224 px", obs["pixels"]),
        ("64 px (the default)", small_obs["pixels"]),
        ("constraint image, 224 px", env.constraint_image(TableRegion(0.55, 0.69, 0.18, 0.30))),
    ]
    figure, axes = plt.subplots(1, 3, figsize=(9, 3.3))
    for axis, (title, image) in zip(axes, panels, strict=True):
        axis.imshow(image)
        axis.set_title(title, fontsize=9)
        axis.set_xticks([])
        axis.set_yticks([])
    figure.tight_layout()
    figure.savefig(ASSETS / "franka_sweep_scene.png", dpi=90)
    env.close()
    small.close()


if __name__ == "__main__":
    ASSETS.mkdir(exist_ok=True)
    dubins_frames()
    dubins_ground_truth()
    franka_sweep_scene()
