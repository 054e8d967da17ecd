"""The trained fallback policy and safety critic, and loading them from a checkpoint."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.modules import ValueOperator

from anysafe_trl.checkpoints import CheckpointError, load_state_strict
from anysafe_trl.modules.conditioned import make_constraint_actor, make_constraint_critic
from anysafe_trl.resumable_training import (
    load_finished_checkpoint,
)

__all__ = ["SafetyNetworks", "load_safety_networks"]


CHECKPOINT_KIND = "reach_avoid_networks"


@dataclass
class SafetyNetworks:
    """A trained fallback policy ``pi(z; c)`` and safety critic ``Q(z, a; c)``.

    Args:
        actor: writes the fallback action.
        critic: writes ``"state_action_value"``.
        metadata: what the caller stored with them (for example the constraint variant).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
        >>> sizes = dict(hidden=(16,), constraint_embed=8)
        >>> networks = SafetyNetworks(make_constraint_actor(6, 6, 1, **sizes),
        ...                           make_constraint_critic(6, 6, 1, **sizes), {})
        >>> td = TensorDict(latent=torch.randn(4, 6), constraint=torch.randn(4, 6), batch_size=[4])
        >>> networks.value(td).shape
        torch.Size([4, 1])
    """

    actor: TensorDictModuleBase
    critic: TensorDictModuleBase
    metadata: dict[str, Any]

    def eval(self) -> SafetyNetworks:
        """Put both networks in eval mode; returns ``self``."""
        self.actor.eval()
        self.critic.eval()
        return self

    @torch.no_grad()
    def value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The safety value ``V(z; c) = Q(z, pi(z; c); c)`` of each row, shape ``[..., 1]``."""
        td = self.actor(tensordict.clone(False))
        return self.critic(td)["state_action_value"]


def load_safety_networks(
    path: str | os.PathLike,
    device: torch.device | str | None = None,
    *,
    actor: TensorDictModuleBase | None = None,
    critic: TensorDictModuleBase | None = None,
) -> SafetyNetworks:
    """Load the networks of a completed [`train_reach_avoid`][] run.

    Args:
        path: the checkpoint file.
        device: device of the returned networks (CPU by default).
        actor: the same-architecture actor, for a run trained with networks of your own
            (the built-in ones are rebuilt from the checkpoint).
        critic: the same-architecture critic, likewise.

    Raises:
        CheckpointError: the file is missing, truncated, of another kind, incomplete, or its
            weights do not fit the networks; or the run used networks of your own and
            ``actor``/``critic`` are not given.
    """
    checkpoint = load_finished_checkpoint(path, CHECKPOINT_KIND)
    if actor is None or critic is None:
        if checkpoint["dims"] is None:
            raise CheckpointError(
                f"{path} was trained with networks of your own: pass actor= and critic= of the "
                "same architecture to load it."
            )
        actor, critic = _build_networks(checkpoint["dims"])
    load_state_strict(actor, checkpoint["state"]["actor"], path)
    load_state_strict(critic, checkpoint["state"]["critic"], path)
    return SafetyNetworks(
        actor.to(device).eval(), critic.to(device).eval(), dict(checkpoint["metadata"])
    )


def _structure(module: torch.nn.Module) -> dict[str, Any]:
    """A module's class, keys and parameter shapes: what a checkpoint of it must match."""
    return {
        "class": type(module).__name__,
        "in_keys": [str(key) for key in module.in_keys],
        "out_keys": [str(key) for key in module.out_keys],
        "shapes": {name: tuple(t.shape) for name, t in module.state_dict().items()},
    }


def _build_networks(dims: dict[str, Any]) -> tuple[TensorDictModule, ValueOperator]:
    shared = {
        "hidden": tuple(dims["hidden"]),
        "constraint_embed": dims["constraint_embed"],
        "latent_key": dims["latent_key"],
        "constraint_key": dims["constraint_key"],
    }
    sizes = (dims["latent_dim"], dims["constraint_dim"], dims["action_dim"])
    return make_constraint_actor(*sizes, **shared), make_constraint_critic(*sizes, **shared)
