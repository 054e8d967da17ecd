"""A constraint-conditioned safety filter for torchrl's ``GymEnv("Pendulum-v1")``.

What a TorchRL user writes around the library for an env of their own: torchrl transforms put
the observation under ``"latent"`` and rescale the torque to ``[-1, 1]``; a `ConstraintRelabel`
draws a forbidden angle per episode; the filter is trained either with `train_reach_avoid`
(DDPG or TD3) or with the user's own loop around `ReachAvoidTD3Loss`; and a
`LeastRestrictiveFilter` keeps a swing-up policy out of the forbidden angle.

The evaluation counts violations on *savable* starts only: starts outside the forbidden arc
from which at least one simple strategy (hold a constant torque, or brake) stays out of it
for the whole horizon, checked on an exact copy of the pendulum's dynamics. Each filter's
switch margin is the smallest that meets a violation target on validation episodes
(`choose_switch_margin`); other episodes, which no choice looked at, report it. Run it from the
repository root::

    python -m examples.pendulum_filter             # DDPG and TD3, discounts 0.9 and 0.99
    python -m examples.pendulum_filter --own-loop  # also the hand-written TD3 loop
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    ActionScaling,
    Compose,
    GymEnv,
    RenameTransform,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.objectives import SoftUpdate

from anysafe_trl.evaluation import choose_switch_margin, wilson_interval
from anysafe_trl.modules import (
    LeastRestrictiveFilter,
    make_constraint_actor,
    make_constraint_critic,
)
from anysafe_trl.objectives import (
    DiscountSchedule,
    ReachAvoidTD3Loss,
    ReachAvoidTrainingConfig,
    SafetyNetworks,
    train_reach_avoid,
)
from anysafe_trl.transforms import ConstraintRelabel

RADIUS = 0.35  # half-width of the forbidden arc, in radians
HORIZON = 100  # evaluation steps (5 s at the env's 20 Hz)


class AngleMargin(nn.Module):
    """``l(z; z_c) = 1 - exp(-d^2 / w^2)`` of the chord ``d`` between two angles' unit vectors.

    The latent is the observation ``(cos theta, sin theta, theta_dot)``; only the angle counts.
    """

    def __init__(self, width: float = 0.5) -> None:
        super().__init__()
        self.width = width

    def forward(self, latent: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """Margins ``[..., 1]`` in ``[0, 1)``: 0 at the forbidden angle."""
        chord = (latent[..., :2] - constraint[..., :2]).pow(2).sum(-1, keepdim=True)
        return 1 - torch.exp(-chord / self.width**2)


MARGIN = AngleMargin()
# The failure set is the arc within RADIUS: its margin threshold, exactly (chord 2 sin(r / 2)).
DELTA = 1 - math.exp(-((2 * math.sin(RADIUS / 2)) ** 2) / MARGIN.width**2)


def angle_bank(count: int, seed: int) -> torch.Tensor:
    """Constraint latents: observations at uniformly drawn angles (zero velocity)."""
    angle = torch.rand(count, generator=torch.Generator().manual_seed(seed)) * 2 * math.pi
    return torch.stack((angle.cos(), angle.sin(), torch.zeros(count)), -1)


def pendulum_env(num_envs: int, seed: int) -> TransformedEnv:
    """``num_envs`` gymnasium pendulums, the observation under ``"latent"``, torque in [-1, 1]."""
    env = TransformedEnv(
        SerialEnv(num_envs, lambda: GymEnv("Pendulum-v1")),
        Compose(
            ActionScaling(),
            RenameTransform(["observation"], ["latent"], create_copy=True),
        ),
    )
    env.set_seed(seed)
    return env


def training_env(num_envs: int, seed: int) -> TransformedEnv:
    """The pendulum with a forbidden angle drawn per episode and 100-step episodes."""
    env = pendulum_env(num_envs, seed)
    env.append_transform(StepCounter(max_steps=100))
    env.append_transform(ConstraintRelabel(angle_bank(1024, seed=1), MARGIN, seed=seed))
    return env


def config_for(
    gamma_final: float, updates: int, algorithm: str = "ddpg"
) -> ReachAvoidTrainingConfig:
    """Small networks and a short run; the discount anneals from 0.85 to ``gamma_final``."""
    return ReachAvoidTrainingConfig(
        updates=updates,
        batch_size=256,
        frames_per_batch=512,
        updates_per_batch=64,
        random_frames=8192,
        hidden=(128, 128),
        constraint_embed=32,
        actor_lr=1e-3,
        gamma_initial=0.85,
        gamma_final=gamma_final,
        gamma_anneal_updates=updates // 2,
        tau=0.01,
        algorithm=algorithm,
        checkpoint_every=updates,
        log_every=max(1, updates // 10),
    )


def own_td3_loop(updates: int, seed: int = 0) -> SafetyNetworks:
    """The other path: the user's loop around ReachAvoidTD3Loss (random-action data)."""
    torch.manual_seed(seed)
    env = training_env(16, seed)
    sizes = dict(hidden=(128, 128), constraint_embed=32)
    actor = make_constraint_actor(3, 3, 1, **sizes)
    critic = make_constraint_critic(3, 3, 1, **sizes)
    loss = ReachAvoidTD3Loss(actor, critic, action_spec=env.action_spec_unbatched)
    updater = SoftUpdate(loss, tau=0.01)
    schedule = DiscountSchedule(loss, initial=0.85, final=0.99, anneal_steps=updates // 2)
    actor_optimizer = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    critic_optimizer = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(100_000),
        batch_size=256,
        transform=ConstraintRelabel(angle_bank(1024, seed=2), MARGIN, seed=seed + 1),
    )
    for _ in range(4):
        buffer.extend(env.rollout(200, break_when_any_done=False).reshape(-1))
    for update in range(updates):
        schedule.step()
        losses = loss(buffer.sample())
        critic_optimizer.zero_grad()
        actor_optimizer.zero_grad()
        (losses["loss_qvalue"] + losses["loss_actor"]).backward()
        critic_optimizer.step()
        if update % 2 == 1:  # TD3's delayed actor
            actor_optimizer.step()
        updater.step()
    # TD3 trains copies of the critic inside the loss: hand the trained one back.
    return SafetyNetworks(actor.eval(), loss.trained_critic().eval(), {"path": "own TD3 loop"})


def pendulum_step(angle, velocity, torque):
    """Gymnasium's Pendulum-v1 dynamics (g = 10, m = l = 1, dt = 0.05), torque in N m."""
    torque = torque.clamp(-2.0, 2.0)
    velocity = (velocity + (15.0 * torch.sin(angle) + 3.0 * torque) * 0.05).clamp(-8.0, 8.0)
    return angle + velocity * 0.05, velocity


def inside(angle, constraint_angle):
    """Whether the pendulum is within RADIUS of the forbidden angle."""
    return torch.cos(angle - constraint_angle) > math.cos(RADIUS)


def savable(angle, velocity, constraint_angle) -> torch.Tensor:
    """Starts from which a constant torque or braking stays out of the arc for HORIZON steps."""
    strategies = [lambda a, v, u=u: torch.full_like(a, u) for u in (-2.0, 0.0, 2.0)]
    strategies.append(lambda a, v: -2.0 * torch.sign(v))
    found = torch.zeros_like(angle, dtype=torch.bool)
    for strategy in strategies:
        a, v, ok = angle.clone(), velocity.clone(), ~inside(angle, constraint_angle)
        for _ in range(HORIZON):
            a, v = pendulum_step(a, v, strategy(a, v))
            ok &= ~inside(a, constraint_angle)
        found |= ok
    return found


def swing_up(td: TensorDict) -> TensorDict:
    """The task policy: pump energy, full torque along the velocity (it sweeps every angle)."""
    velocity = td["latent"][..., 2:3]
    return td.set("action", torch.where(velocity >= 0, 1.0, -1.0))


# Seeds of the starts and forbidden angles: the switch margin is chosen on the validation
# episodes, and the test episodes report the chosen filter.
SPLIT_SEEDS = {"validation": 123, "test": 456}


class Episodes:
    """One split's pendulums: starts, forbidden angles and the savable starts among them."""

    def __init__(self, num_envs: int, seed: int) -> None:
        self.env, self.seed = pendulum_env(num_envs, seed=seed), seed
        self.start = self.env.reset()
        angle = torch.atan2(self.start["latent"][:, 1], self.start["latent"][:, 0])
        generator = torch.Generator().manual_seed(seed + 7)
        self.forbidden = torch.rand(num_envs, generator=generator) * 2 * math.pi
        self.keep = savable(angle, self.start["latent"][:, 2], self.forbidden)
        zeros = torch.zeros(num_envs)
        self.constraints = torch.stack((self.forbidden.cos(), self.forbidden.sin(), zeros), -1)

    @torch.no_grad()
    def rollout(self, policy) -> TensorDict:
        """``HORIZON`` steps of every pendulum under ``policy``, from the split's starts.

        The simulators are reseeded and reset first: a rollout that only passed the starts
        in would go on from where the previous one left the simulators.
        """
        self.env.set_seed(self.seed)
        start = self.env.reset()
        if not torch.equal(start["latent"], self.start["latent"]):
            raise RuntimeError("reseeding the pendulums did not give the split's starts again")
        return self.env.rollout(HORIZON, policy, auto_reset=False, tensordict=start)

    def violated(self, rollout: TensorDict) -> torch.Tensor:
        """Whether each savable start's episode entered its forbidden arc."""
        reached = torch.atan2(rollout["next", "latent"][..., 1], rollout["next", "latent"][..., 0])
        return inside(reached, self.forbidden.unsqueeze(-1)).any(-1)[self.keep]

    def shield(self, networks: SafetyNetworks):
        """The swing-up policy filtered by ``networks``, as a function of the switch margin."""
        return lambda switch_margin: LeastRestrictiveFilter(
            swing_up,
            networks.actor,
            networks.critic,
            threshold=DELTA,
            switch_margin=switch_margin,
            constraint=self.constraints,
        )


def measured(episodes: Episodes, policy) -> dict[str, float]:
    """Violations on the savable starts, with their interval, and the share of steps filtered."""
    rollout = episodes.rollout(policy)
    violated = episodes.violated(rollout)
    filtered = rollout["filtered"].float().mean().item() if "filtered" in rollout.keys() else 0.0
    low, high = wilson_interval(int(violated.sum()), len(violated))
    return {
        "savable_starts": len(violated),
        "violations": violated.float().mean().item(),
        "violations_ci95": [low, high],
        "steps_filtered": filtered,
    }


def main(argv: list[str] | None = None) -> dict[str, dict]:
    """Train each setting, choose its switch margin on validation, report it on test."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=20_000)
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.9, 0.99])
    parser.add_argument(
        "--switch-margins", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2, 0.3]
    )
    parser.add_argument("--violation-target", type=float, default=0.05)
    parser.add_argument("--algorithms", nargs="+", choices=["ddpg", "td3"], default=["ddpg", "td3"])
    parser.add_argument("--own-loop", action="store_true", help="also the hand-written TD3 loop")
    parser.add_argument("--eval-envs", type=int, default=200)
    parser.add_argument("--out", type=Path, default=Path("runs/pendulum"))
    args = parser.parse_args(argv)
    splits = {name: Episodes(args.eval_envs, seed) for name, seed in SPLIT_SEEDS.items()}
    results = {"unfiltered": {"test": measured(splits["test"], swing_up)}}
    trained = {}
    for algorithm in args.algorithms:
        for gamma in args.gammas:
            name = f"{algorithm} gamma {gamma}"
            start = time.perf_counter()
            trained[name] = train_reach_avoid(
                training_env(16, seed=0),
                config_for(gamma, args.updates, algorithm),
                args.out / f"{algorithm}-gamma{gamma}.pt",
                replay_transform=ConstraintRelabel(angle_bank(1024, seed=2), MARGIN, seed=1),
                progress=False,
            )
            print(f"trained {name} in {time.perf_counter() - start:.0f} s")
    if args.own_loop:
        trained["own TD3 loop gamma 0.99"] = own_td3_loop(args.updates)
    validation, test = splits["validation"], splits["test"]
    for name, networks in trained.items():
        choice = choose_switch_margin(
            validation.shield(networks),
            validation.rollout,
            validation.violated,
            target=args.violation_target,
            margins=args.switch_margins,
        )
        print(f"\n{name}: validation, {int(validation.keep.sum())} savable starts\n")
        print(choice.table())
        results[name] = {"switch_margin": choice.switch_margin, "validation": choice}
        if choice.switch_margin is not None:
            shield = test.shield(networks)(choice.switch_margin)
            results[name]["test"] = measured(test, shield)
    print()
    for name, values in results.items():
        if "test" not in values:
            print(f"{name:>28}: no switch margin met {args.violation_target} on validation")
            continue
        row = values["test"]
        low, high = row["violations_ci95"]
        margin = f" at switch margin {values['switch_margin']:g}" if name in trained else ""
        print(
            f"{name:>28}{margin}: test violations on {row['savable_starts']} savable starts "
            f"{row['violations']:.3f} [{low:.3f}, {high:.3f}], steps filtered "
            f"{row['steps_filtered']:.3f}"
        )
    return results


if __name__ == "__main__":
    main()
