"""Update throughput of ReachAvoidDDPGLoss against torchrl's DDPGLoss, and imagined collection.

``python -m benchmarks.reach_avoid_update``. Both losses get identical networks (the recipe's
``quick`` sizes: 3 x 256 with LayerNorm, a 288-entry latent and constraint) and the same
batches; one update is the loss, one backward and both Adam steps, plus a soft target update.
The baseline is plain DDPG with torchrl's TD(0) target on a reward, measured in the same run,
eagerly and under ``torch.compile``. Then imagined transitions per second are measured with
torchrl's ``Collector`` on a ``LatentImaginationEnv`` under ``ConstraintRelabel`` (256 imagined
envs, the quick world model's sizes, untrained weights).
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.objectives import DDPGLoss, SoftUpdate

from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import (
    CosineMargin,
    FailureProjector,
    make_constraint_actor,
    make_constraint_critic,
)
from anysafe_trl.objectives import ReachAvoidDDPGLoss
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

LATENT, HIDDEN, BATCH = 288, (256, 256, 256), 256


def batch(generator: torch.Generator) -> TensorDict:
    """One replay batch with both a margin and a reward, so either loss can read it."""

    def draw(*shape):
        return torch.randn(*shape, generator=generator)

    flags = torch.zeros(BATCH, 1, dtype=torch.bool)
    return TensorDict(
        latent=draw(BATCH, LATENT),
        constraint=draw(BATCH, LATENT),
        action=draw(BATCH, 1).clamp(-1, 1),
        next=TensorDict(
            latent=draw(BATCH, LATENT),
            constraint=draw(BATCH, LATENT),
            margin=draw(BATCH, 1),
            reward=draw(BATCH, 1),
            done=flags,
            terminated=flags.clone(),
            batch_size=[BATCH],
        ),
        batch_size=[BATCH],
    )


def make_loss(
    kind: str,
    *,
    fused: bool = False,
    saturation_penalty: float = 0.0,
    reach_avoid_loss: type[ReachAvoidDDPGLoss] = ReachAvoidDDPGLoss,
):
    """Networks, loss, optimisers and target updater of one kind (same seed for both).

    Args:
        kind: ``"reach_avoid"`` or ``"ddpg"`` (torchrl's `DDPGLoss` on a reward).
        fused: Adam's fused implementation, as the filter stage's training uses.
        saturation_penalty: the reach-avoid loss's ``saturation_penalty`` (the recipes' 1e-3).
        reach_avoid_loss: the reach-avoid loss class (a variant of `ReachAvoidDDPGLoss`).
    """
    torch.manual_seed(0)
    actor = make_constraint_actor(LATENT, LATENT, 1, hidden=HIDDEN, constraint_embed=256)
    critic = make_constraint_critic(LATENT, LATENT, 1, hidden=HIDDEN, constraint_embed=256)
    if kind == "reach_avoid":
        loss = reach_avoid_loss(
            actor, critic, gamma=0.99, delay_actor=True, saturation_penalty=saturation_penalty
        )
    else:
        loss = DDPGLoss(actor, critic, delay_actor=True)
        loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    optimisers = [
        torch.optim.Adam(loss.actor_network_params.values(True, True), 1e-4, fused=fused),
        torch.optim.Adam(loss.value_network_params.values(True, True), 1e-3, fused=fused),
    ]
    return loss, updater, optimisers


def apply_update(compute, optimisers, updater: SoftUpdate, sample: TensorDict) -> None:
    """One update: the losses on ``sample``, their backward, the Adam steps, the targets."""
    losses = compute(sample)
    for optimiser in optimisers:
        optimiser.zero_grad(set_to_none=True)
    sum(value for key, value in losses.items() if key.startswith("loss_")).backward()
    for optimiser in optimisers:
        optimiser.step()
    updater.step()


def updates_per_second(kind: str, compiled: bool, steps: int, batches: list) -> float:
    """Timed updates after a warm-up (which also triggers compilation)."""
    loss, updater, optimisers = make_loss(kind)
    compute = torch.compile(loss) if compiled else loss

    def update(sample):
        apply_update(compute, optimisers, updater, sample)

    for sample in batches[:5]:
        update(sample)
    start = time.perf_counter()
    for i in range(steps):
        update(batches[i % len(batches)])
    return steps / (time.perf_counter() - start)


def quick_imagination_env() -> TransformedEnv:
    """256 imagined envs at the quick world model's sizes (untrained), under relabelling."""
    torch.manual_seed(0)
    model = RSSMWorldModel(RSSMConfig(stoch_dim=32, deter_dim=256, hidden_dim=256, channels=16))
    starts = model.initial_state(torch.Size([4096])).apply(torch.randn_like)
    bank = torch.randn(4096, model.latent_dim)
    return TransformedEnv(
        LatentImaginationEnv(model, starts, num_envs=256, seed=0),
        Compose(
            StepCounter(max_steps=16),
            ConstraintRelabel(bank, CosineMargin(FailureProjector(model.latent_dim)), seed=0),
        ),
    )


def quick_actor() -> TensorDictModuleBase:
    """The fallback policy at the quick sizes."""
    return make_constraint_actor(LATENT, LATENT, 1, hidden=HIDDEN, constraint_embed=256)


def collection_rate(frames: int) -> float:
    """Imagined transitions per second through ``Collector``, 256 envs, with relabelling."""
    collector = Collector(
        quick_imagination_env(),
        quick_actor(),
        frames_per_batch=4096,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )
    iterator = iter(collector)
    next(iterator)  # warm-up batch
    start = time.perf_counter()
    collected = sum(batch.batch_size.numel() for batch in iterator)
    seconds = time.perf_counter() - start
    collector.shutdown()
    return collected / seconds


def main() -> None:
    """Print updates/s of both losses, eager and compiled, and the collection rate."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--no-compile", action="store_true")
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    batches = [batch(generator) for _ in range(8)]
    modes = [False] if args.no_compile else [False, True]
    for compiled in modes:
        # alternate the two kinds twice so drifts of the machine hit both alike
        rates = {"ddpg": [], "reach_avoid": []}
        for _ in range(2):
            for kind in rates:
                rates[kind].append(updates_per_second(kind, compiled, args.steps, batches))
        ddpg, ours = max(rates["ddpg"]), max(rates["reach_avoid"])
        label = "torch.compile" if compiled else "eager"
        print(
            f"{label:>13}: DDPGLoss {ddpg:.1f} updates/s, ReachAvoidDDPGLoss {ours:.1f} "
            f"updates/s, ratio {ours / ddpg:.2f}"
        )
    print(f"imagined transitions collected: {collection_rate(4096 * 9):,.0f} per second")


if __name__ == "__main__":
    main()
