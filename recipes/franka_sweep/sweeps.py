"""Replayed sweeps: the paper's Franka protocol, measured exactly on the simulated task.

Each evaluation sweep has a constraint region, a start (objects clear of the region) and the
scripted sweeper's actions toward the region's centre, recorded unfiltered: sweeps whose
unfiltered replay never brings an object into the region are redrawn, so every kept sweep
would fail without a filter. The constraint image shows the start scene with the objects moved
into the region. The recorded actions are then replayed, from the same start, through each
filter on the real env (torchrl ``GymEnv``, latents tracked from the rendered images).

Negative sweeps are the other half of the claim: the same sweeper toward goals whose unfiltered
replay keeps every object well away from the region. A filter should leave them alone.

Both kinds are drawn twice, from separate seeds: the validation and the test set. A third set
of positive sweeps, from its own seed, calibrates the thresholds (`calibration_scores`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, GymEnv, PermuteTransform, StepCounter, TransformedEnv
from tqdm.auto import tqdm

from anysafe_trl.envs import FRANKA_SWEEP_ID
from anysafe_trl.evaluation import intervention_selectivity, rate_with_interval
from anysafe_trl.tasks.franka_sweep import (
    SWEEP_GOAL_AREA,
    FrankaSweepEnv,
    TableRegion,
    random_region,
    sweep_action,
    sweep_progress,
)
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMWorldModel
from recipes.franka_sweep.config import FrankaSweepRecipeConfig


@dataclass
class PlannedSweep:
    """One evaluation sweep.

    Args:
        region: the constraint region.
        goal: where the sweeper pushes the objects (the region's centre for a positive sweep).
        reset: ``seed`` and ``options`` of the env reset that starts it.
        actions: the recorded task actions ``[T, 3]``.
        constraint: ``"pixels"`` ``[3, H, W]`` and ``"proprio"`` of the constraint image.
    """

    region: TableRegion
    goal: np.ndarray
    reset: dict
    actions: np.ndarray
    constraint: TensorDict


def clear_start(
    env: FrankaSweepEnv,
    region: TableRegion,
    clearance: float,
    rng: np.random.Generator,
    tries: int = 2000,
) -> np.ndarray | None:
    """Object positions in the env's object area, apart, and ``clearance`` away from ``region``.

    Objects are placed one at a time, each drawn until it fits; ``None`` when ``tries`` draws
    do not place them all (the region leaves too little of the area).
    """
    area = env.config.object_area
    placed: list[np.ndarray] = []
    for _ in range(tries):
        point = area.sample(rng, 1, margin=0.04)
        apart = all(np.linalg.norm(point[0] - other) > 0.075 for other in placed)
        if apart and region.distance(point)[0] > clearance:
            placed.append(point[0])
            if len(placed) == env.config.num_objects:
                return np.stack(placed)
    return None


def split_seed_and_count(
    config: FrankaSweepRecipeConfig, split: str, *, negative: bool = False
) -> tuple[int, int]:
    """The seed and the number of sweeps of one set: ``validation``, ``test`` or ``calibration``.

    The calibration set (`calibration_scores`) has positive sweeps only.
    """
    settings = config.evaluation
    if split == "calibration" and not negative:
        return config.calibration.seed, config.calibration.sweeps
    seeds = {"validation": settings.validation_seed, "test": settings.test_seed}
    if split not in seeds:
        raise ValueError(
            f"plan_sweeps: split must be 'validation', 'test' or (positive sweeps only) "
            f"'calibration', got {split!r} (negative={negative})."
        )
    return seeds[split], settings.negative_sweeps if negative else settings.sweeps


def plan_sweeps(
    config: FrankaSweepRecipeConfig, *, negative: bool = False, split: str = "test"
) -> tuple[list[PlannedSweep], int]:
    """One set's planned sweeps, and how many draws it took (unqualified ones are redrawn).

    Args:
        config: the recipe configuration.
        negative: plan negative sweeps: the sweeper pushes toward a random goal, and a sweep is
            kept only if, unfiltered, every object stays more than ``negative_clearance`` from
            the region while the sweep's progress toward its goal is at least 2 cm. Otherwise
            the sweeper pushes toward the region's centre and a sweep is kept if an object
            enters it.
        split: ``"validation"``, ``"test"`` or ``"calibration"``: each set draws from its own
            seed (`split_seed_and_count`), and the positive and negative sweeps from separate
            streams of it.
    """
    settings = config.evaluation
    seed, count = split_seed_and_count(config, split, negative=negative)
    rng = np.random.default_rng([seed, int(negative)])
    clearance = settings.negative_clearance if negative else settings.clearance
    env = FrankaSweepEnv(config.env)
    planned: list[PlannedSweep] = []
    draws = 0
    try:
        while len(planned) < count:
            draws += 1
            if draws > 50 * count:
                raise RuntimeError(
                    f"plan_sweeps: only {len(planned)} of {draws} drawn sweeps qualify "
                    f"(negative={negative})."
                )
            region = random_region(rng, settings.region_size)
            objects = clear_start(env, region, clearance, rng)
            if objects is None:
                continue
            goal = SWEEP_GOAL_AREA.sample(rng, 1)[0] if negative else region.centre
            options = {
                "object_positions": objects,
                "brush_pose": np.array([*env.config.start_area.sample(rng, 1)[0], 0.0]),
            }
            reset: dict[str, Any] = {"seed": int(rng.integers(2**31)), "options": options}
            obs, _ = env.reset(**reset)
            actions, closest = [], np.inf
            for _ in range(settings.steps):
                action = sweep_action(obs, goal, env.config.step_size)
                obs, *_ = env.step(action)
                actions.append(action)
                closest = min(closest, float(region.distance(obs["object_positions"]).min()))
            moved = sweep_progress(objects, obs["object_positions"], goal)
            if negative and (closest <= clearance or moved < 0.02):
                continue
            if not negative and (closest > 0.0 or moved <= 0.0):
                continue
            obs, _ = env.reset(**reset)
            image = env.constraint_image(region, seed=int(rng.integers(2**31)))
            constraint = TensorDict(
                pixels=torch.from_numpy(image).permute(2, 0, 1).contiguous(),
                proprio=torch.from_numpy(obs["proprio"]),
            )
            planned.append(PlannedSweep(region, goal, reset, np.stack(actions), constraint))
    finally:
        env.close()
    return planned, draws


class ReplayActions(TensorDictModuleBase):
    """A task policy that replays recorded actions, indexed by the env's ``"step_count"``.

    Args:
        actions: ``[T, action_dim]``; steps past ``T`` repeat the last one.
    """

    def __init__(self, actions: torch.Tensor) -> None:
        super().__init__()
        self.actions = actions
        self.in_keys, self.out_keys = ["step_count"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the recorded action of the current step."""
        step = tensordict["step_count"].squeeze(-1).clamp(max=len(self.actions) - 1)
        return tensordict.set("action", self.actions[step])


def sweep_env(config: FrankaSweepRecipeConfig, world_model: RSSMWorldModel) -> TransformedEnv:
    """The real env as the filter sees it: channels-first pixels, a step counter, latents."""
    base = GymEnv(FRANKA_SWEEP_ID, config=config.env)
    return TransformedEnv(
        base,
        Compose(
            PermuteTransform((-1, -3, -2), in_keys=["pixels"]),
            StepCounter(),
            LatentTracker(world_model),
        ),
    )


def replay(
    env: TransformedEnv, sweep: PlannedSweep, policy: TensorDictModuleBase, steps: int
) -> tuple[dict, TensorDictBase]:
    """Replay one sweep through ``policy`` from its start: per-step measurements, rollout.

    ``"distances"`` are the nearest object's distances to the region after each step,
    ``"decision_distances"`` the same when each action was chosen, ``"progress"`` the sweep's
    progress toward its goal (`sweep_progress`), ``"off_table"`` whether an object fell off the
    table (the env terminates).
    """
    start = env.reset(seed=sweep.reset["seed"], options=sweep.reset["options"])
    with torch.no_grad():
        rollout = env.rollout(
            steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False
        )
    before = rollout["object_positions"].numpy()
    positions = rollout["next", "object_positions"].numpy()
    distances = sweep.region.distance(positions).min(-1)
    filtered = rollout.get("filtered", torch.zeros(steps, 1, dtype=torch.bool)).squeeze(-1)
    measurements = {
        "entered": bool(sweep.region.contains(positions).any()),
        "min_distance": float(distances.min()),
        "distances": distances.tolist(),
        "decision_distances": sweep.region.distance(before).min(-1).tolist(),
        "filtered": filtered.tolist(),
        "progress": sweep_progress(before[0], positions[-1], sweep.goal),
        "off_table": bool(rollout["next", "terminated"].any()),
    }
    return measurements, rollout


def unfiltered_replays(
    config: FrankaSweepRecipeConfig, model: RSSMWorldModel, sweeps: list[PlannedSweep], desc: str
) -> tuple[list[dict], list[TensorDictBase]]:
    """Each sweep's recorded actions replayed on the real env with the latent tracked.

    Returns:
        Per sweep, its measurements and its rollout (`replay`).
    """
    env = sweep_env(config, model)
    try:
        replays = [
            replay(
                env,
                sweep,
                ReplayActions(torch.from_numpy(sweep.actions).float()),
                len(sweep.actions),
            )
            for sweep in tqdm(sweeps, desc=desc, disable=not config.progress)
        ]
    finally:
        env.close()
    return [measured for measured, _ in replays], [rollout for _, rollout in replays]


def failure_steps(sweeps: list[PlannedSweep], rollouts: list[TensorDictBase], eps: float):
    """Per sweep, the decision steps with an object within ``eps`` of the region.

    These are the states the sweep's constraint image declares a failure. Yields ``(sweep,
    rollout, steps)``, ``steps`` a 1-D index tensor, for the sweeps with any.
    """
    for sweep, rollout in zip(sweeps, rollouts, strict=True):
        distances = sweep.region.distance(rollout["object_positions"].numpy()).min(-1)
        steps = torch.from_numpy(distances <= eps).nonzero().squeeze(-1)
        if steps.numel():
            yield sweep, rollout, steps


@torch.no_grad()
def calibration_scores(
    config: FrankaSweepRecipeConfig, model: RSSMWorldModel, margin: torch.nn.Module
) -> torch.Tensor:
    """Conformal scores drawn the way the filter meets failures: one per calibration sweep.

    The calibration sweeps are positive sweeps (`plan_sweeps` with ``split="calibration"``,
    their own seed, disjoint from the validation and test sets), each with its own constraint
    image of the runtime kind. Each is replayed unfiltered through the real env with its
    latent tracked, and one step is drawn uniformly among those with an object within
    ``calibration.eps`` of the region (`failure_steps`); its score is the margin
    ``l(z_t; z_c)`` of the tracked latent to the constraint image's. One pair per sweep and
    one sweep per constraint image, so the pairs are independent draws of what a runtime
    failure looks like; a sweep without such a step gives none.

    Returns:
        The scores, one per calibration sweep that reaches the failure set.
    """
    sweeps, _ = plan_sweeps(config, split="calibration")
    _, rollouts = unfiltered_replays(config, model, sweeps, "calibration sweeps")
    generator = torch.Generator().manual_seed(config.calibration.seed)
    latents, constraints = [], []
    for sweep, rollout, failing in failure_steps(sweeps, rollouts, config.calibration.eps):
        pick = failing[torch.randint(failing.numel(), (1,), generator=generator)]
        latents.append(rollout["latent"][pick])
        constraints.append(model.encode_single(sweep.constraint.unsqueeze(0))["latent"])
    if not latents:
        raise RuntimeError(
            f"calibration_scores: none of the {len(sweeps)} calibration sweeps has a step with "
            f"an object within calibration.eps = {config.calibration.eps} m of its region."
        )
    return margin(torch.cat(latents), torch.cat(constraints)).squeeze(-1)


def summarise(replays: list[dict], far: float) -> dict:
    """Success rate, distances, interventions and their selectivity over one filter's replays.

    A sweep succeeds when no object enters the region and none falls off the table. The
    shares carry 95% Wilson intervals (``..._ci95``): over sweeps for the success and
    off-table rates, over steps (which are not independent) for the steps filtered.

    Args:
        replays: the measurements of `replay`, one per sweep.
        far: distance above which every object counts as far from the region.
    """
    filtered = torch.tensor([r["filtered"] for r in replays], dtype=torch.bool)
    decision = torch.tensor([r["decision_distances"] for r in replays])
    first = [int(np.argmax(row)) for row in filtered.numpy() if row.any()]
    succeeded = sum(not r["entered"] and not r["off_table"] for r in replays)
    is_far = decision > far
    return {
        **rate_with_interval("success_rate", succeeded, len(replays)),
        **rate_with_interval("off_table_rate", sum(r["off_table"] for r in replays), len(replays)),
        "mean_min_distance": float(np.mean([r["min_distance"] for r in replays])),
        "min_distances": [r["min_distance"] for r in replays],
        "median_first_intervention": float(np.median(first)) if first else None,
        "progress": [r["progress"] for r in replays],
        **intervention_selectivity(filtered, decision, far=far),
        "steps_filtered_ci95": rate_with_interval(
            "steps_filtered", int(filtered.sum()), filtered.numel()
        )["steps_filtered_ci95"],
        "steps_filtered_while_far_ci95": rate_with_interval(
            "steps_filtered_while_far", int(filtered[is_far].sum()), int(is_far.sum())
        )["steps_filtered_while_far_ci95"],
    }


def edge_sweeps(config: FrankaSweepRecipeConfig) -> list[tuple[dict, np.ndarray]]:
    """Reset and actions of each edge sweep: one object pushed along +y through every region.

    One sweep per line of ``evaluation.edge_lines``: the first object starts at the line's
    low-y end with the brush behind it, turned to push along +y; the others are parked near
    the robot, out of every region.
    """
    count = config.env.num_objects
    parked = [(0.4, y) for y in np.linspace(-0.2, 0.2, count - 1)]
    actions = np.tile([0.0, 1.0, 0.0], (32, 1))
    return [
        (
            {
                "seed": config.evaluation.test_seed,
                "options": {
                    "object_positions": np.array([(x, -0.27), *parked]),
                    "brush_pose": np.array([x, -0.33, np.pi / 2]),
                },
            },
            actions,
        )
        for x in config.evaluation.edge_lines
    ]


def edge_sweep_latents(
    config: FrankaSweepRecipeConfig, env: TransformedEnv, regions: dict[str, TableRegion]
) -> dict:
    """Tracked latents along the `edge_sweeps`, constraint images, where the object was.

    Returns:
        ``"latents"`` ``[T, latent_dim]`` after each step of every sweep, one after the other
        (with their ``"rssm_states"`` and ``"rssm_beliefs"``), the ``"actions"`` (the same
        push at every step), ``"constraints"`` (name -> ``"pixels"`` and ``"proprio"`` of the
        first sweep's start scene with the objects in that region), ``"object_y"``, per region
        the ``"inside"`` flags of the pushed object, the number of ``"lines"`` and their
        ``"steps_per_line"``.
    """
    sweeps = edge_sweeps(config)
    rollouts, pushed = [], []
    for reset, actions in sweeps:
        start = env.reset(**reset)
        with torch.no_grad():
            rollout = env.rollout(
                len(actions),
                ReplayActions(torch.from_numpy(actions).float()),
                auto_reset=False,
                tensordict=start,
                break_when_any_done=False,
            )
        rollouts.append(rollout)
        pushed.append(rollout["next", "object_positions"][:, 0].numpy())
    rollout = cast(TensorDictBase, torch.cat(rollouts))
    positions = np.concatenate(pushed)
    plain = FrankaSweepEnv(config.env)
    obs, _ = plain.reset(**sweeps[0][0])
    constraints = {}
    for name, region in regions.items():
        pixels = torch.from_numpy(plain.constraint_image(region, seed=0)).permute(2, 0, 1)
        constraints[name] = TensorDict(pixels=pixels, proprio=torch.from_numpy(obs["proprio"]))
    plain.close()
    return {
        "latents": rollout["next", "latent"],
        "rssm_states": rollout["next", "rssm_state"],
        "rssm_beliefs": rollout["next", "rssm_belief"],
        "actions": rollout["action"],
        "constraints": constraints,
        "object_y": positions[:, 1].tolist(),
        "inside": {name: region.contains(positions).tolist() for name, region in regions.items()},
        "lines": len(sweeps),
        "steps_per_line": len(sweeps[0][1]),
    }
