"""How much the env's Euler step changes the Dubins ground truth, and a check of the Euler set.

Run from the repository root: ``python -m benchmarks.ground_truth_discretisation``. On the
evaluation grid (41 x 41 positions of ``[-1.1, 1.1]^2`` at 6 headings) around 50 random disk
centres in ``[-0.5, 0.5]^2``, it prints the share of states that
`EulerAvoidSet` (the env's dynamics) and the continuous-time
`DubinsAvoidSet` label differently, the same for the Euler set
at a 50 times smaller step (its continuous-time limit), the head-on escape distances, and how
many of the states the Euler set calls unsafe near its boundary a random search of
piecewise-constant action sequences can save (it should be none).
"""

from __future__ import annotations

import argparse
import math

import torch

from anysafe_trl.tasks.dubins import (
    AvoidGrid,
    DubinsAvoidSet,
    DubinsCarParams,
    EulerAvoidSet,
    dubins_step,
    heading_slice_states,
)


def label_difference(first, second, states: torch.Tensor, centres: torch.Tensor) -> float:
    """Share of (state, centre) pairs the two ground truths label differently."""
    differ = [first.is_safe(states, c) != second.is_safe(states, c) for c in centres]
    return torch.stack(differ).float().mean().item()


def head_on_distance(truth: EulerAvoidSet) -> float:
    """Smallest distance from which a car heading straight at the disk can escape."""
    distances = torch.linspace(0.9, 1.3, 4001, dtype=torch.float64)
    states = torch.stack((-distances, torch.zeros_like(distances), torch.zeros_like(distances)), -1)
    return distances[truth.is_safe(states, torch.zeros(2, dtype=torch.float64))].min().item()


def random_escapes(truth: EulerAvoidSet, params: DubinsCarParams, states: int, tries: int) -> int:
    """States called unsafe (value in (-0.02, 0)) that a random action sequence saves."""
    generator = torch.Generator().manual_seed(0)
    pool = torch.rand(200 * states, 3, generator=generator)
    pool[:, :2] = (2 * pool[:, :2] - 1) * 1.5
    pool[:, 2] = (2 * pool[:, 2] - 1) * math.pi
    value = truth.value(pool, torch.zeros(2))
    borderline = pool[(value < 0) & (value > -0.02)][:states]
    starts = borderline.repeat_interleave(tries, 0)
    switches = torch.randint(1, 60, (len(starts), 6), generator=generator).cumsum(1)
    signs = torch.randint(-1, 2, (len(starts), 6), generator=generator).float()
    state, closest = starts, starts[:, :2].norm(dim=-1)
    for t in range(200):
        action = signs.gather(1, (t >= switches).sum(1).clamp(max=5)[:, None])
        state = dubins_step(state, action, params)
        closest = torch.minimum(closest, state[:, :2].norm(dim=-1))
    escaped = (closest > truth.eps) & (truth.value(state, torch.zeros(2)) > 0)
    return int(escaped.reshape(len(borderline), tries).any(1).sum())


def main() -> None:
    """Print the label differences, the head-on distances and the random-search check."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--eps", type=float, default=0.5)
    parser.add_argument("--states", type=int, default=300, help="borderline states searched")
    parser.add_argument("--tries", type=int, default=2000, help="action sequences per state")
    args = parser.parse_args()
    params = DubinsCarParams()
    dynamics = {"speed": params.speed, "max_turn_rate": params.max_turn_rate}
    euler = EulerAvoidSet(args.eps, dt=params.dt, **dynamics)
    fine = EulerAvoidSet(args.eps, dt=params.dt / 50, **dynamics)
    solved = DubinsAvoidSet.solve(args.eps, grid=AvoidGrid(), **dynamics)
    states = heading_slice_states([k * math.pi / 4 for k in range(6)], 1.1, 41).reshape(-1, 3)
    centres = torch.rand(50, 2, generator=torch.Generator().manual_seed(0)) - 0.5
    unsafe = torch.stack([~euler.is_safe(states, c) for c in centres]).float().mean().item()
    print(
        f"eps {args.eps}, {len(states) * len(centres)} (state, centre) pairs, "
        f"{unsafe:.2%} unsafe for the Euler car"
    )
    print(
        f"Euler (dt {params.dt}) vs continuous-time solve: labels differ on "
        f"{label_difference(euler, solved, states, centres):.3%}"
    )
    print(
        f"Euler (dt {params.dt / 50:g}) vs continuous-time solve: labels differ on "
        f"{label_difference(fine, solved, states, centres):.3%} (the solve's grid error)"
    )
    print(
        f"head-on escape distance: {head_on_distance(euler):.4f} m (dt {params.dt}), "
        f"{head_on_distance(fine):.4f} m (dt {params.dt / 50:g})"
    )
    saved = random_escapes(euler, params, args.states, args.tries)
    print(
        f"random search: {saved} of {args.states} borderline unsafe states escaped "
        f"with {args.tries} action sequences each"
    )


if __name__ == "__main__":
    main()
