"""World-model training steps/s, and imagination in one batch against a loop over single envs.

Run from the repository root: ``python -m benchmarks.world_model_speed [--preset quick]``. The
baseline steps 256 single imagined envs one after the other, as a per-env loop does; both run
in this process with the same model.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv

from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.world_models import RSSMWorldModel, RSSMWorldModelLoss
from recipes.dubins import PRESETS


def training_step(model: RSSMWorldModel, batch: int, length: int):
    """One training step of ``model`` on a fixed random window batch, as a callable."""
    size, config = model.config.image_size, model.config
    window = TensorDict(
        pixels=torch.randint(0, 256, (batch, length, 3, size, size), dtype=torch.uint8),
        proprio=torch.rand(batch, length, config.proprio_dim),
        prev_action=torch.rand(batch, length, config.action_dim) * 2 - 1,
        batch_size=[batch, length],
    )
    loss = RSSMWorldModelLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> None:
        values = loss(window)
        optimizer.zero_grad()
        sum(value for key, value in values.items() if key.startswith("loss_")).backward()
        optimizer.step()

    return step


def training_steps_per_second(model: RSSMWorldModel, batch: int, length: int, steps: int) -> float:
    step = training_step(model, batch, length)
    step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


@torch.no_grad()
def imagined_steps_per_second(model: RSSMWorldModel, num_envs: int, horizon: int, batched: bool):
    bank = model.initial_state(torch.Size([1024]))
    bank["state"].normal_()
    sizes = [num_envs] if batched else [1] * num_envs
    envs = [
        TransformedEnv(
            LatentImaginationEnv(model, bank, num_envs=size, seed=i), StepCounter(max_steps=horizon)
        )
        for i, size in enumerate(sizes)
    ]
    for env in envs:
        env.rollout(2)
    start = time.perf_counter()
    for env in envs:
        env.rollout(horizon)
    return num_envs * horizon / (time.perf_counter() - start)


def main() -> None:
    """Print both measurements for a preset's world model."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="quick", choices=list(PRESETS))
    parser.add_argument("--train-steps", type=int, default=10)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=16)
    args = parser.parse_args()
    config = PRESETS[args.preset][1]
    torch.manual_seed(0)
    model = RSSMWorldModel(config.world_model.model)
    training = config.world_model.training
    batch, length = training.batch_size, training.slice_len
    rate = training_steps_per_second(model, batch, length, args.train_steps)
    print(f"preset {args.preset}: torch {torch.get_num_threads()} threads")
    print(f"  training: {rate:.2f} steps/s ({batch} x {length} windows)")
    model.eval()
    batched = imagined_steps_per_second(model, args.num_envs, args.horizon, batched=True)
    looped = imagined_steps_per_second(model, args.num_envs, args.horizon, batched=False)
    print(f"  imagination, {args.num_envs} envs in one batch: {batched:.0f} env steps/s")
    print(f"  imagination, {args.num_envs} single envs in a loop: {looped:.0f} env steps/s")
    print(f"  batched / looped: {batched / looped:.0f}x")


if __name__ == "__main__":
    main()
