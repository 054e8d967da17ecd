"""What a reach-avoid run checkpoints beside its weights, to resume bit for bit."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase

from anysafe_trl.objectives.reach_avoid import (
    ReachAvoidDDPGLoss,
    ReachAvoidTD3Loss,
)
from anysafe_trl.resumable_training import (
    random_state,
    set_random_state,
)


class _CollectionState:
    """The replay buffer, the collector's current transition and the env's generators.

    A checkpoint entry: empty unless ``exact`` (a resumed run then refills its buffer). A
    state loaded before the buffer and collector exist is applied when they are attached,
    with torch's random state of the checkpoint: building the collector draws from it (the
    policy runs once to find its outputs).
    """

    def __init__(self, env: EnvBase, *, exact: bool) -> None:
        self.env = env
        self.exact = exact
        self.buffer: ReplayBuffer | None = None
        self.collector: Collector | None = None
        self._loaded: dict[str, Any] = {}

    def _generators(self) -> list[torch.Generator]:
        """The private generators of the env and its transforms, in module order."""
        return [
            value
            for module in self.env.modules()
            for value in vars(module).values()
            if isinstance(value, torch.Generator)
        ]

    def attach(self, buffer: ReplayBuffer, collector: Collector) -> None:
        self.buffer, self.collector = buffer, collector
        if not self._loaded:
            return
        transitions = self._loaded["transitions"]
        if transitions["rows"]:
            buffer.extend(TensorDict(transitions["data"], batch_size=[transitions["rows"]]))
        buffer.writer.load_state_dict(self._loaded["writer"])  # where the next write goes
        # A tensordict's state dict flattens nested keys ("collector.traj_ids") and its
        # load_state_dict(strict=False) does not put them back: the trajectory ids are set here.
        carrier = TensorDict(self._loaded["carrier"], batch_size=collector._carrier.batch_size)
        collector._carrier.update(carrier.unflatten_keys("."))
        collector._traj_pool.load_state_dict(self._loaded["traj_pool"])  # the next trajectory id
        for generator, state in zip(self._generators(), self._loaded["generators"], strict=True):
            generator.set_state(state)
        set_random_state(self._loaded["random_state"])

    def state_dict(self) -> dict[str, Any]:
        if not self.exact or self.buffer is None or self.collector is None:
            return {}
        return {
            # The filled rows only, copied: the storage is allocated at its full capacity, and a
            # view would save all of it.
            "transitions": {
                "rows": len(self.buffer),
                "data": (
                    self.buffer.storage[: len(self.buffer)].clone().to_dict() if self.buffer else {}
                ),
            },
            "writer": self.buffer.writer.state_dict(),
            "carrier": self.collector._carrier.state_dict(),
            "traj_pool": self.collector._traj_pool.state_dict(),
            "generators": [generator.get_state() for generator in self._generators()],
            "random_state": random_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._loaded = dict(state)


class _TrainedCritic:
    """The loss's trained critic as a checkpoint entry (TD3 keeps its weights in the loss)."""

    def __init__(self, loss: ReachAvoidDDPGLoss | ReachAvoidTD3Loss) -> None:
        self.loss = loss

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.loss.trained_critic().state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.loss.trained_critic().load_state_dict(state)
