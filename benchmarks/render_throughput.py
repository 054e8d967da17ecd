"""Frames per second of the torch Dubins renderer against matplotlib drawing the same picture.

Run from the repository root: ``python -m benchmarks.render_throughput``. Two matplotlib
baselines are timed in the same run: the straightforward script (a new figure per image, as
dataset scripts usually do) and matplotlib's fastest use (one figure, artists moved per image).
Compare ratios across machines, not frames/s.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from anysafe_trl.tasks.dubins import DubinsCarSprite, render_dubins


class MatplotlibDubins:
    """The same picture drawn with matplotlib: one figure reused, artists moved per frame."""

    def __init__(self, image_size: int, half_width: float = 1.5) -> None:
        self.image_size, self.half_width = image_size, half_width
        self.sprite = DubinsCarSprite()
        self.figure = plt.figure(figsize=(1, 1), dpi=image_size)
        axes = self.figure.add_axes((0, 0, 1, 1))
        axes.set_xlim(-half_width, half_width)
        axes.set_ylim(-half_width, half_width)
        axes.set_axis_off()
        self.dot = axes.add_patch(Circle((0, 0), self.sprite.dot_radius, color="black", lw=0))
        self.arrow = axes.add_patch(Polygon(np.zeros((7, 2)), closed=True, color="black", lw=0))

    def _arrow_outline(self, x: float, y: float, theta: float) -> np.ndarray:
        s = self.sprite
        base = s.arrow_length - s.head_length
        w, hw = s.shaft_half_width, s.head_half_width
        local = np.array(
            [[0, -w], [base, -w], [base, -hw], [s.arrow_length, 0], [base, hw], [base, w], [0, w]]
        )
        rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        return local @ rotation.T + np.array([x, y])

    def __call__(self, state: np.ndarray) -> np.ndarray:
        x, y, theta = state
        self.dot.center = (x, y)
        self.arrow.set_xy(self._arrow_outline(x, y, theta))
        self.figure.canvas.draw()
        return np.asarray(self.figure.canvas.buffer_rgba())[..., :3]

    def close(self) -> None:
        """Release the figure."""
        plt.close(self.figure)


def matplotlib_new_figure(state: np.ndarray, image_size: int) -> np.ndarray:
    """The straightforward script: build, draw and close a figure for every image."""
    drawer = MatplotlibDubins(image_size)
    image = drawer(state)
    drawer.close()
    return image


def frames_per_second(render, batches, repeats: int) -> float:
    render(batches[0][:1])  # warm-up
    start = time.perf_counter()
    frames = 0
    for _ in range(repeats):
        for batch in batches:
            render(batch)
            frames += len(batch)
    return frames / (time.perf_counter() - start)


def main() -> None:
    """Print frames/s of the renderers and the torch renderer's speed-up for each image size."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--batch", type=int, default=1024, help="frames per torch call")
    parser.add_argument("--matplotlib-frames", type=int, default=100)
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    scale, shift = torch.tensor([2.8, 2.8, 6.28]), torch.tensor([1.4, 1.4, 3.14])
    states = torch.rand(args.batch, 3, generator=generator) * scale - shift
    few = states[: args.matplotlib_frames].numpy()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, torch batch {args.batch}")
    header = ("size", "torch fps", "mpl new-figure fps", "mpl reused fps", "vs new", "vs reused")
    print("{:>5} {:>10} {:>19} {:>15} {:>8} {:>10}".format(*header))
    for size in args.sizes:
        ours = frames_per_second(partial(render_dubins, image_size=size), [states], repeats=5)
        one_per_image = partial(matplotlib_new_figure, image_size=size)
        new_figure = frames_per_second(lambda s, f=one_per_image: [f(r) for r in s], [few[:20]], 1)
        reused = MatplotlibDubins(size)
        reused_fps = frames_per_second(lambda s, f=reused: [f(r) for r in s], [few], repeats=1)
        reused.close()
        print(
            f"{size:>5} {ours:>10.0f} {new_figure:>19.0f} {reused_fps:>15.0f} "
            f"{ours / new_figure:>7.0f}x {ours / reused_fps:>9.0f}x"
        )


if __name__ == "__main__":
    main()
