"""Why a Dubins filter loses a rollout: a late switch, or a fallback that steers into the disk.

Run from the repository root on a run folder whose filters are trained:
``python -m benchmarks.dubins_fallback --run-dir runs/dubins-quick --variant privileged_any``.
For the variant (any of the recipe's), it prints

- on the evaluation grid, for the states 0.6 to 1.2 m from a constraint heading within 1 rad
  of it (but not straight at it, where both turns escape), the share where the actor turns
  away from the constraint and the share where the critic values turning away fully above
  turning toward it fully: a critic that knows which way is safe under an actor that does
  not is an actor stuck, not a wrong value;
- for the closed-loop rollouts of the evaluation that end in the disk, whether the filter
  switched to the fallback only once the true value was already negative (too late: the
  value's fault) or while the car could still escape (the fallback's fault), and the
  fallback's actions on the filtered steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import torch

from recipes.dubins.closed_loop import whole_rollouts
from recipes.dubins.config import PRESETS
from recipes.dubins.context import grid_inputs, load_run_context, variant_constraints
from recipes.dubins.filters import VARIANTS, build_variant
from recipes.dubins.pipeline import RECIPE

NEAR = (0.6, 1.2)
HEADING = (0.1, 1.0)


def bearing_to(centres: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """Angle from each car's heading to its constraint, in ``(-pi, pi]`` (> 0: on the left)."""
    offset = centres - states[..., :2]
    angle = torch.atan2(offset[..., 1], offset[..., 0]) - states[..., 2]
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


@torch.no_grad()
def turn_preferences(variant, parts, networks, context) -> dict[str, float]:
    """On grid states near and heading at a constraint: who turns away, actor or critic."""
    states = context.grid_states
    count = actor_away = critic_away = 0
    for centre, constraint in zip(*variant_constraints(variant, context), strict=True):
        inputs = grid_inputs(parts, variant.privileged, context, constraint)
        distance = (states[:, :2] - centre).norm(dim=-1)
        bearing = bearing_to(centre, states)
        near = (distance > NEAR[0]) & (distance < NEAR[1])
        near &= (bearing.abs() > HEADING[0]) & (bearing.abs() < HEADING[1])
        away = -torch.sign(bearing[near])
        action = networks.actor(inputs[near].clone())["action"].squeeze(-1)
        value = {}
        for turn in (1.0, -1.0):
            fixed = inputs[near].clone().set("action", torch.full((int(near.sum()), 1), turn))
            value[turn] = networks.critic(fixed)["state_action_value"].squeeze(-1)
        turning_away = torch.where(away > 0, value[1.0], value[-1.0])
        turning_toward = torch.where(away > 0, value[-1.0], value[1.0])
        count += int(near.sum())
        actor_away += int((torch.sign(action) == away).sum())
        critic_away += int((turning_away > turning_toward).sum())
    return {
        "states": count,
        "actor_turns_away": actor_away / count,
        "critic_prefers_turning_away": critic_away / count,
    }


@torch.no_grad()
def lost_rollouts(config, variant, parts, networks, context) -> dict[str, float]:
    """The evaluation's rollouts that end in the disk, split by the true value at the switch."""
    eps = config.ground_truth.eps
    truth = context.truths[eps]
    every = torch.arange(config.evaluation.rollouts)
    rollout = whole_rollouts(config, variant, parts, networks, context, eps, every)
    centres = rollout["centre"][:, 0]
    done = rollout["next", "done"].squeeze(-1)
    alive = torch.cat((torch.ones_like(done[:, :1]), ~done[:, :-1].cumsum(1).bool()), 1)
    inside = (rollout["next", "state"][..., :2] - centres[:, None]).norm(dim=-1) <= eps
    lost = (inside & alive).any(1)
    filtered = rollout["filtered"].squeeze(-1) & alive
    late = fallback_lost = never = 0
    for car in lost.nonzero().squeeze(-1).tolist():
        switches = filtered[car].nonzero().squeeze(-1)
        if switches.numel() == 0:
            never += 1
            continue
        state = rollout["state"][car, switches[0]]
        value = truth.value(state[None], centres[car][None]).item()
        if value <= 0:
            late += 1
        else:
            fallback_lost += 1
    actions = rollout["action"].squeeze(-1)[filtered]
    away = -torch.sign(bearing_to(centres[:, None], rollout["state"]))[filtered]
    start_values = truth.value(rollout["state"][lost, 0], centres[lost])
    lost_turns = rollout["action"].squeeze(-1)[lost][filtered[lost]].abs()
    return {
        "rollouts": len(every),
        "lost": int(lost.sum()),
        "never_switched": never,
        "switched_too_late": late,
        "switched_in_time_fallback_lost": fallback_lost,
        "filtered_steps": int(filtered.sum()),
        "fallback_action_mean": actions.mean().item(),
        "fallback_turns_away": (torch.sign(actions) == away).float().mean().item(),
        "lost_start_value_median": start_values.median().item(),
        "lost_starts_within_0.05": int((start_values <= 0.05).sum()),
        "lost_filtered_steps": lost_turns.numel(),
        "lost_turn_median": lost_turns.median().item(),
        "lost_full_turn_share": (lost_turns >= 0.99).float().mean().item(),
    }


def main() -> None:
    """Print who turns away near the disk, and why the lost rollouts were lost."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--variant", default="anysafe", choices=sorted(VARIANTS))
    parser.add_argument(
        "--hard-starts",
        action="store_true",
        help="classify the hard-start rollouts (every start heads at its constraint)",
    )
    parser.add_argument(
        "--fallback-candidates",
        type=int,
        default=None,
        help="turn rates the critic may pick over the actor's (0: the actor alone); the preset's "
        "by default",
    )
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS[args.preset][1], run_dir=args.run_dir, progress=False)
    evaluation = config.evaluation
    if args.hard_starts:
        evaluation = dataclasses.replace(evaluation, facing=evaluation.hard_facing)
    if args.fallback_candidates is not None:
        evaluation = dataclasses.replace(evaluation, fallback_candidates=args.fallback_candidates)
    config = dataclasses.replace(config, evaluation=evaluation)
    run = RECIPE.artefacts(config)
    shared, context = load_run_context(config, run, args.variant)
    variant = VARIANTS[args.variant]
    parts = build_variant(config, variant, shared, run.projector)
    networks = run.networks(variant)
    print(f"{args.variant} on {args.run_dir}")
    grid = turn_preferences(variant, parts, networks, context)
    print(
        f"grid, {grid['states']} states {NEAR[0]}-{NEAR[1]} m from a constraint heading "
        f"{HEADING[0]}-{HEADING[1]} rad off it: the actor turns away on "
        f"{grid['actor_turns_away']:.3f}, the critic prefers turning away on "
        f"{grid['critic_prefers_turning_away']:.3f}"
    )
    loop = lost_rollouts(config, variant, parts, networks, context)
    print(
        f"closed loop: {loop['lost']} of {loop['rollouts']} rollouts lost; switched too late "
        f"(true value <= 0 at the first switch) {loop['switched_too_late']}, switched in time "
        f"and the fallback lost it {loop['switched_in_time_fallback_lost']}, never switched "
        f"{loop['never_switched']}; on the {loop['filtered_steps']} filtered steps the "
        f"fallback's mean action is {loop['fallback_action_mean']:+.3f} and it turns away from "
        f"the constraint on {loop['fallback_turns_away']:.3f}"
    )
    if loop["lost"]:
        print(
            f"lost rollouts: median true value at the start {loop['lost_start_value_median']:.3f} "
            f"({loop['lost_starts_within_0.05']} within 0.05); on their "
            f"{loop['lost_filtered_steps']} filtered steps the median |action| is "
            f"{loop['lost_turn_median']:.3f}, a full turn (>= 0.99) on "
            f"{loop['lost_full_turn_share']:.3f}"
        )


if __name__ == "__main__":
    main()
