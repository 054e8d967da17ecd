"""Our torch avoid-set solver against hj_reachability on the same grid: agreement and speed.

Run from the repository root after ``pip install -e ".[gt]"``:
``python -m benchmarks.ground_truth_agreement [--num-xy 201 --num-theta 72]``.
Both solvers run in this process on this machine; hj_reachability is timed twice, the first time
including JAX's compilation.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from anysafe_trl.tasks.dubins import AvoidGrid, DubinsAvoidSet
from benchmarks.hj_reference import hj_dubins_avoid_value


def agreement(ours: np.ndarray, reference: np.ndarray, inside: np.ndarray) -> dict[str, float]:
    """Sign agreement and unsafe-set IoU of two value grids on the nodes where ``inside``."""
    a, b = ours[inside], reference[inside]
    unsafe_a, unsafe_b = a <= 0, b <= 0
    clear = np.abs(b) > 0.05
    return {
        "sign agreement": float(np.mean(unsafe_a == unsafe_b)),
        "sign agreement where |V| > 0.05": float(np.mean(unsafe_a[clear] == unsafe_b[clear])),
        "unsafe IoU": float((unsafe_a & unsafe_b).sum() / (unsafe_a | unsafe_b).sum()),
        "max |difference|": float(np.abs(a - b).max()),
    }


def main() -> None:
    """Solve with both, then print agreement on ``[-1.1, 1.1]^2`` and the time ratio."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--extent", type=float, default=2.5)
    parser.add_argument("--num-xy", type=int, default=101)
    parser.add_argument("--num-theta", type=int, default=64)
    parser.add_argument("--eps", type=float, default=0.5)
    parser.add_argument("--horizon", type=float, default=3.0, help="hj_reachability horizon (s)")
    args = parser.parse_args()
    grid = AvoidGrid(args.extent, args.num_xy, args.num_theta)

    start = time.perf_counter()
    ours = DubinsAvoidSet.solve(args.eps, grid=grid)
    ours_seconds = time.perf_counter() - start
    start = time.perf_counter()
    reference = hj_dubins_avoid_value(
        args.extent, args.num_xy, args.num_theta, args.eps, horizon=args.horizon
    )
    first_seconds = time.perf_counter() - start
    start = time.perf_counter()
    hj_dubins_avoid_value(args.extent, args.num_xy, args.num_theta, args.eps, horizon=args.horizon)
    hj_seconds = time.perf_counter() - start

    values = ours.values.permute(2, 1, 0).numpy()  # [theta, y, x] -> [x, y, theta], as hj's grid
    x, y, _ = (axis.numpy() for axis in grid.nodes())
    inside = (np.abs(x)[:, None, None] <= 1.1) & (np.abs(y)[None, :, None] <= 1.1)
    inside = np.broadcast_to(inside, values.shape)
    size = f"{args.num_xy} x {args.num_xy} x {args.num_theta}"
    print(f"grid {size} on [-{args.extent}, {args.extent}]^2, eps {args.eps}")
    print(f"{int(inside.sum())} nodes in [-1.1, 1.1]^2; torch {torch.get_num_threads()} threads")
    for name, number in agreement(values, reference, inside).items():
        print(f"  {name:<34} {number:.4f}")
    info = ours.info
    print(f"  ours: {ours_seconds:.2f} s ({info['iterations']} iterations, ", end="")
    print(f"last change {info['last_change']:.1e})")
    print(f"  hj_reachability: {hj_seconds:.2f} s ({first_seconds:.2f} s with compilation)")
    ratio, with_compile = hj_seconds / ours_seconds, first_seconds / ours_seconds
    print(f"  time ratio hj / ours: {ratio:.1f}x ({with_compile:.1f}x with compilation)")


if __name__ == "__main__":
    main()
