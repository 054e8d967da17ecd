"""CPU estimates of the ``paper`` presets' training stages, from a few timed steps of each.

Run from the repository root, with the machine to itself: ``python -m
benchmarks.paper_estimates [--recipes dubins franka_sweep] [--steps 3]``. For each recipe's
``paper`` preset, at its sizes and with untrained weights:

- world model: a training step on random ``batch_size x slice_len`` windows (the loss, its
  backward and the Adam step; the Franka auxiliary head is left out);
- filter updates: one reach-avoid DDPG update of the preset's networks at the world model's
  latent size (loss, backward, both Adam steps, the soft target update);
- imagination: the preset's ``imagined_envs`` imagined envs stepped as one batch, per
  collected frame.

Each is timed over ``--steps`` repetitions after one warm-up and multiplied by its count in
the preset (world-model steps; filter updates; frames collected, ``updates / updates_per_batch
x frames_per_batch``), which is the stated extrapolation: the estimate for one filter on this
CPU, with data loading, checkpoints and evaluation left out. The peak resident memory of the
process is printed after each recipe.
"""

from __future__ import annotations

import argparse
import functools
import resource
import time

import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.objectives import SoftUpdate

from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
from anysafe_trl.objectives import ReachAvoidDDPGLoss
from anysafe_trl.world_models import RSSMWorldModel
from benchmarks.reach_avoid_update import apply_update
from benchmarks.world_model_speed import training_step
from recipes import dubins, franka_sweep
from recipes.dubins.task import DubinsTask
from recipes.franka_sweep.task import FrankaSweepTask

RECIPES = {
    "dubins": (dubins.PRESETS, DubinsTask()),
    "franka_sweep": (franka_sweep.PRESETS, FrankaSweepTask()),
}


def seconds_per_call(call, repeats: int) -> float:
    """Mean wall time of ``call`` over ``repeats`` calls, after one warm-up call."""
    call()
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - start) / repeats


def filter_update(latent: int, action: int, training, batch: int):
    """One reach-avoid DDPG update at the preset's network sizes, as a callable."""
    kwargs = {"hidden": training.hidden, "constraint_embed": training.constraint_embed}
    actor = make_constraint_actor(latent, latent, action, **kwargs)
    critic = make_constraint_critic(latent, latent, action, **kwargs)
    loss = ReachAvoidDDPGLoss(actor, critic, gamma=training.gamma_final, delay_actor=True)
    updater = SoftUpdate(loss, tau=training.tau)
    optimisers = [
        torch.optim.Adam(loss.actor_network_params.values(True, True), training.actor_lr),
        torch.optim.Adam(loss.value_network_params.values(True, True), training.critic_lr),
    ]
    flags = torch.zeros(batch, 1, dtype=torch.bool)
    sample = TensorDict(
        latent=torch.randn(batch, latent),
        constraint=torch.randn(batch, latent),
        action=torch.rand(batch, action) * 2 - 1,
        next=TensorDict(
            latent=torch.randn(batch, latent),
            constraint=torch.randn(batch, latent),
            margin=torch.randn(batch, 1),
            done=flags,
            terminated=flags.clone(),
            batch_size=[batch],
        ),
        batch_size=[batch],
    )

    return functools.partial(apply_update, loss, optimisers, updater, sample)


def imagined_batch(model: RSSMWorldModel, num_envs: int, horizon: int):
    """One step of ``num_envs`` imagined envs in one batch, random actions, as a callable."""
    starts = model.initial_state(torch.Size([1024])).apply(torch.randn_like)
    env = TransformedEnv(
        LatentImaginationEnv(model, starts, num_envs=num_envs, seed=0),
        StepCounter(max_steps=horizon),
    )
    state = env.reset()

    @torch.no_grad()
    def step() -> None:
        nonlocal state
        state = step_mdp(env.rand_step(state))
        if state["done"].any():
            state = env.reset()

    return step


def estimate(name: str, steps: int) -> None:
    """Print the timed steps and the extrapolated stage times of one recipe's paper preset."""
    presets, task = RECIPES[name]
    config = presets["paper"][1]
    torch.manual_seed(0)
    model = RSSMWorldModel(task.settings(config).world_model)
    wm = config.world_model.training
    training = config.filter.training
    frames = training.updates // training.updates_per_batch * training.frames_per_batch
    rows = [
        (
            f"world-model step ({wm.batch_size} x {wm.slice_len}, {model.config.image_size} px)",
            seconds_per_call(training_step(model, wm.batch_size, wm.slice_len), steps),
            wm.steps,
        ),
        (
            f"filter update (batch {training.batch_size}, latent {model.latent_dim})",
            seconds_per_call(
                filter_update(
                    model.latent_dim, model.config.action_dim, training, training.batch_size
                ),
                steps,
            ),
            training.updates,
        ),
    ]
    model.eval()
    imagine = imagined_batch(model, config.filter.imagined_envs, config.filter.horizon)
    per_frame = seconds_per_call(imagine, steps) / config.filter.imagined_envs
    rows.append((f"imagined frame ({config.filter.imagined_envs} envs a batch)", per_frame, frames))
    print(f"{name} paper preset, torch {torch.get_num_threads()} thread(s)")
    print(f"  {'step':<46} {'ms each':>10} {'count':>9} {'estimate':>11}")
    for what, seconds, count in rows:
        print(f"  {what:<46} {1000 * seconds:>10.3f} {count:>9} {seconds * count / 3600:>9.3f} h")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"  peak resident memory of this process so far: {peak:.1f} GiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    for name in args.recipes:
        estimate(name, args.steps)


if __name__ == "__main__":
    main()
