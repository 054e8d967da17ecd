"""Where the Dubins filter's recall goes: the calibrated failure set or the learned value.

Run from the repository root on a run folder whose ``anysafe`` filter is trained:
``python -m benchmarks.dubins_recall --run-dir runs/dubins-quick``. On the evaluation's grid
images and constraints (the recipe's own), it prints

- the share of grid states inside the calibrated failure set ``l(z; z_c) <= delta``, by true
  distance to the constraint (the failure set's true extent);
- the failure set's effective radius per constraint: the largest distance at which at least
  half of a 0.01 m ring of grid states is inside;
- the filter's confusion against the ground truth of the disk of radius ``eps``, and against
  the ground truth of a disk of that effective radius (what the filter was taught to avoid);
- the share of truly safe grid states the filter calls unsafe, by the angle between the car's
  heading and the bearing to the constraint;
- for the hard starts (every start heads at its constraint), the true value at the start of
  the rollouts the filter lost against those it kept: how close to the edge of the safe set
  the lost ones began;
- on truly safe grid states near the edge (true value below 0.35 m) heading within 45 deg of
  the constraint, the share called safe by three readings of the same margin: the critic, the
  lowest margin along the world model's imagination of the fallback (`ImaginedFallbackValue`),
  and the lowest margin along the fallback's real path in the env (latents tracked from the
  real images); then the gap between the imagined and the real margins, step by step, when
  the imagination replays the real path's actions. A critic that matches the imagination and
  not the real path learned what it was shown: the imagination is what is pessimistic.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from anysafe_trl.evaluation import SafetyConfusion
from anysafe_trl.modules import ImaginedFallbackValue
from anysafe_trl.tasks.dubins import EulerAvoidSet
from recipes.dubins.closed_loop import closed_loop, rollout_assignment, rollout_env
from recipes.dubins.config import PRESETS
from recipes.dubins.context import load_run_context
from recipes.dubins.filters import VARIANTS, build_variant
from recipes.dubins.pipeline import RECIPE

DISTANCE_BINS = (0.0, 0.4, 0.5, 0.55, 0.6, 0.7, 0.8, 1.0, 2.0)
EDGE_STATES_PER_CONSTRAINT = 60
PATH_STEPS = 30


def effective_radius(inside: torch.Tensor, distance: torch.Tensor, floor: float) -> float:
    """Largest ring radius (0.01 m rings from ``floor``) at which half the states are inside."""
    radii = torch.arange(floor, 1.0, 0.01)
    share = torch.stack(
        [inside[(distance >= r) & (distance < r + 0.01)].float().mean() for r in radii]
    )
    return float(radii[share >= 0.5].max()) + 0.01 if (share >= 0.5).any() else floor


@torch.no_grad()
def main() -> None:
    """Print the failure set's extent and the filter's confusion against both truths."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/dubins-quick"))
    parser.add_argument("--preset", default="quick")
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS[args.preset][1], run_dir=args.run_dir, progress=False)
    run = RECIPE.artefacts(config)
    shared, context = load_run_context(config, run)
    parts = build_variant(config, VARIANTS["anysafe"], shared, run.projector)
    networks = run.networks("anysafe")
    eps, env = config.ground_truth.eps, config.env
    delta = context.thresholds[eps]
    grid = context.grid_states
    bins = torch.tensor(DISTANCE_BINS)
    inside_count, ring_count = torch.zeros(len(bins) - 1), torch.zeros(len(bins) - 1)
    angle_bins = 8
    missed, safe_count = torch.zeros(angle_bins), torch.zeros(angle_bins)
    radii, totals = [], {}
    for centre, constraint in zip(context.centres, context.constraint_latents, strict=True):
        distance = (grid[:, :2] - centre).norm(dim=-1)
        margin = parts.margin(context.grid_latents, constraint.expand(len(grid), -1))
        inside = margin.squeeze(-1) <= delta
        ring = torch.bucketize(distance, bins, right=True) - 1
        inside_count += torch.bincount(ring[inside], minlength=len(bins) - 1)[: len(bins) - 1]
        ring_count += torch.bincount(ring, minlength=len(bins) - 1)[: len(bins) - 1]
        radius = effective_radius(inside, distance, floor=eps - 0.2)
        radii.append(radius)
        value = networks.value(parts.network_inputs(context.grid_latents, constraint))
        predicted_safe = value.squeeze(-1) > delta
        dynamics = {"speed": env.speed, "dt": env.dt, "max_turn_rate": env.max_turn_rate}
        truth = context.truths[eps].is_safe(grid, centre)
        effective = EulerAvoidSet(radius, **dynamics).is_safe(grid, centre)
        for name, labels in (("disk of radius eps", truth), ("effective disk", effective)):
            confusion = SafetyConfusion.from_labels(predicted_safe, labels)
            totals[name] = totals[name] + confusion if name in totals else confusion
        bearing = torch.atan2(centre[1] - grid[:, 1], centre[0] - grid[:, 0])
        offset = torch.remainder(grid[:, 2] - bearing + math.pi, 2 * math.pi) - math.pi
        sector = (offset.abs() / (math.pi / angle_bins)).long().clamp(max=angle_bins - 1)
        safe_count += torch.bincount(sector[truth], minlength=angle_bins)
        missed += torch.bincount(sector[truth & ~predicted_safe], minlength=angle_bins)
    print(f"eps {eps}, delta {delta:.4f}, {len(context.centres)} constraints")
    print("share of grid states inside the calibrated failure set, by true distance:")
    for low, high, share in zip(bins[:-1], bins[1:], inside_count / ring_count, strict=True):
        print(f"  [{low:.2f}, {high:.2f}) m: {share:.3f}")
    radii = torch.tensor(radii)
    print(
        f"effective radius: mean {radii.mean():.3f}, min {radii.min():.3f}, max {radii.max():.3f} m"
    )
    for name, confusion in totals.items():
        summary = confusion.summary()
        print(
            f"against the truth of the {name}: recall {summary['recall']:.4f}, "
            f"FPR {summary['fpr']:.4f}, B.Acc. {summary['balanced_accuracy']:.4f}"
        )
    shares = (missed / safe_count).tolist()
    sectors = ", ".join(
        f"{180 * k / angle_bins:.1f}-{180 * (k + 1) / angle_bins:.1f} deg: {share:.3f}"
        for k, share in enumerate(shares)
    )
    print(f"safe states called unsafe, by |heading - bearing to the constraint|: {sectors}")
    hard = dataclasses.replace(
        config,
        evaluation=dataclasses.replace(config.evaluation, facing=config.evaluation.hard_facing),
    )
    _, results = closed_loop(hard, VARIANTS["anysafe"], parts, networks, context, eps)
    centres, _, starts = rollout_assignment(hard, VARIANTS["anysafe"], context, eps)
    start_value = context.truths[eps].value(starts, centres)
    lost = results["failed"].reshape(-1)
    for name, chosen in (("lost", lost), ("kept", ~lost)):
        values = start_value[chosen]
        quantiles = (
            torch.quantile(values, torch.tensor([0.0, 0.5, 1.0])).tolist() if len(values) else []
        )
        print(
            f"hard starts {name}: {int(chosen.sum())}, true value at the start (min, median, "
            f"max): {', '.join(f'{q:.3f}' for q in quantiles)} m"
        )

    print_imagination_drift(config, parts, networks, context, eps)


def edge_states(context, truth, per_constraint: int) -> dict[str, torch.Tensor]:
    """Truly safe grid states within 0.35 m of the edge, heading within 45 deg of the disk."""
    generator = torch.Generator().manual_seed(0)
    grid, picked = context.grid_states, {"states": [], "constraints": []}
    for centre, constraint in zip(context.centres, context.constraint_latents, strict=True):
        bearing = torch.atan2(centre[1] - grid[:, 1], centre[0] - grid[:, 0])
        offset = torch.remainder(grid[:, 2] - bearing + math.pi, 2 * math.pi) - math.pi
        value = truth.value(grid, centre)
        near = ((value > 0) & (value < 0.35) & (offset.abs() < math.pi / 4)).nonzero()[:, 0]
        near = near[torch.randperm(len(near), generator=generator)[:per_constraint]]
        picked["states"].append(grid[near])
        picked["constraints"].append(constraint.expand(len(near), -1))
    return {key: torch.cat(value) for key, value in picked.items()}


def print_imagination_drift(config, parts, networks, context, eps) -> None:
    """Critic, imagination and real path on the edge states; the imagined margins' drift."""
    delta = context.thresholds[eps]
    edge = edge_states(context, context.truths[eps], EDGE_STATES_PER_CONSTRAINT)
    count = len(edge["states"])
    condition = parts.condition(edge["constraints"])
    margin = TensorDictModule(parts.margin, ["latent", "constraint_latent"], ["margin"])
    env = rollout_env(config, VARIANTS["anysafe"], parts, context, count)
    start = env.reset(TensorDict(state=edge["states"], batch_size=[count]), set_state=True)
    start.update({"constraint": condition, "constraint_latent": edge["constraints"]})
    start = networks.actor(start)
    critic = networks.critic(start.clone())["state_action_value"]
    imagined = ImaginedFallbackValue(
        context.world_model, networks.actor, margin, horizon=PATH_STEPS
    )
    imagined_value = imagined(start.clone())["state_action_value"]

    def fallback(td):
        return networks.actor(td.set("constraint", condition))

    path = env.rollout(
        PATH_STEPS, fallback, tensordict=start, auto_reset=False, break_when_any_done=False
    )
    done = path["next", "done"].squeeze(-1)
    in_episode = (done.cumsum(-1) - done.int()) == 0
    constraints = edge["constraints"][:, None].expand(-1, PATH_STEPS, -1)
    real = parts.margin(path["latent"], constraints).squeeze(-1)
    replayed = [start["latent"]]
    state, belief = start["rssm_state"], start["rssm_belief"]
    for step in range(PATH_STEPS - 1):
        prior = context.world_model.imagine(
            TensorDict(
                state=state, belief=belief, action=path["action"][:, step], batch_size=[count]
            ),
            sample=False,
        )
        state, belief = prior["state"], prior["belief"]
        replayed.append(prior["latent"])
    replayed = parts.margin(torch.stack(replayed, 1), constraints).squeeze(-1)
    real_lowest = real.masked_fill(~in_episode, math.inf).amin(-1)
    print(
        f"{count} truly safe states within 0.35 m of the edge, heading within 45 deg of the disk; "
        f"called safe by the critic {(critic > delta).float().mean():.3f}, by the fallback's "
        f"imagination over {PATH_STEPS} steps {(imagined_value > delta).float().mean():.3f}, by "
        f"the margins along its real path {(real_lowest > delta).float().mean():.3f}"
    )
    gaps = ", ".join(
        f"{step}: {(replayed - real)[in_episode[:, step], step].mean():+.3f}"
        for step in (1, 4, 8, 12, 16, 24)
    )
    print(f"imagined minus real margin on the real path's actions, by step: {gaps}")


if __name__ == "__main__":
    main()
