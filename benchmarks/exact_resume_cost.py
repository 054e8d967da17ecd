"""What ``ReachAvoidTrainingConfig(exact_resume=True)`` adds to each filter checkpoint.

``python -m benchmarks.exact_resume_cost``. An exact resume stores the replay buffer, the
collector's current transition and the env's generators in every checkpoint. Measured here at
the Dubins ``quick`` filter's sizes (a 288-entry latent, 3 x 256 networks, 256 imagined envs,
a 200,000-transition buffer), with the buffer full, its worst case: transitions are collected
from a ``LatentImaginationEnv`` under ``ConstraintRelabel`` (untrained weights) and repeated
until the buffer is full. The baseline is the checkpoint without them (networks, targets and
optimisers), written in the same run; both go through ``save_checkpoint`` (serialise, hash,
atomic write) and are read back with ``load_checkpoint``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

from anysafe_trl.checkpoints import load_checkpoint, save_checkpoint
from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
from anysafe_trl.objectives import ReachAvoidDDPGLoss, ReachAvoidTrainingConfig
from anysafe_trl.objectives.exact_resume import _CollectionState
from benchmarks.reach_avoid_update import LATENT, quick_actor, quick_imagination_env


def networks_state(latent: int, config: ReachAvoidTrainingConfig) -> dict:
    """Networks, targets and both Adam states after one update: the baseline checkpoint."""
    sizes = dict(hidden=config.hidden, constraint_embed=config.constraint_embed)
    actor = make_constraint_actor(latent, latent, 1, **sizes)
    critic = make_constraint_critic(latent, latent, 1, **sizes)
    loss = ReachAvoidDDPGLoss(actor, critic, gamma=0.99, delay_actor=True)
    optimisers = [
        torch.optim.Adam(loss.actor_network_params.values(True, True)),
        torch.optim.Adam(loss.value_network_params.values(True, True)),
    ]
    for parameter in loss.parameters():
        parameter.grad = torch.zeros_like(parameter)
    for optimiser in optimisers:
        optimiser.step()
    return {"loss": loss.state_dict(), "optimisers": [o.state_dict() for o in optimisers]}


def full_buffer_state(config: ReachAvoidTrainingConfig) -> dict:
    """The checkpoint entry of an exact resume (the trainer's own) with a full buffer."""
    env = quick_imagination_env()
    collector = Collector(
        env,
        quick_actor(),
        frames_per_batch=config.frames_per_batch * 4,
        total_frames=config.frames_per_batch * 4,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector)).reshape(-1)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size), sampler=RandomSampler(), batch_size=256
    )
    while len(buffer) < config.buffer_size:
        buffer.extend(batch[: config.buffer_size - len(buffer)])
    collection = _CollectionState(env, exact=True)
    collection.attach(buffer, collector)
    state = collection.state_dict()
    collector.shutdown()
    return state


def write_and_read(path: Path, payload: dict) -> tuple[float, float, int]:
    start = time.perf_counter()
    save_checkpoint(path, "benchmark", payload)
    written = time.perf_counter() - start
    start = time.perf_counter()
    load_checkpoint(path, "benchmark")
    return written, time.perf_counter() - start, path.stat().st_size


def main() -> None:
    """Print the write and read times and sizes of both checkpoints, and their ratios."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--buffer-size", type=int, default=ReachAvoidTrainingConfig.buffer_size)
    args = parser.parse_args()
    config = ReachAvoidTrainingConfig(buffer_size=args.buffer_size)
    collection = full_buffer_state(config)
    baseline = networks_state(LATENT, config)
    folder = Path(tempfile.mkdtemp())
    plain = write_and_read(folder / "plain.pt", baseline)
    exact = write_and_read(folder / "exact.pt", {**baseline, "collection": collection})
    for label, (written, read, size) in (("baseline", plain), ("exact resume", exact)):
        print(
            f"{label:>12}: {size / 1e6:8.1f} MB, written in {written:6.2f} s, read in {read:6.2f} s"
        )
    print(
        f"exact / baseline: size {exact[2] / plain[2]:.1f}x, write {exact[0] / plain[0]:.1f}x, "
        f"read {exact[1] / plain[1]:.1f}x (buffer of {config.buffer_size:,} transitions, full)"
    )


if __name__ == "__main__":
    main()
