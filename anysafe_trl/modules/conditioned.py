"""Constraint-conditioned actor ``pi(z; c)`` and critic ``Q(z, a; c)``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator

__all__ = ["ConstraintConditionedMLP", "make_constraint_actor", "make_constraint_critic"]


class ConstraintConditionedMLP(nn.Module):
    """An MLP on ``[inputs | E(c)]``, where ``E`` is one linear layer embedding the constraint.

    Hidden layers are Linear, LayerNorm and SiLU (torchrl's `MLP`).

    Args:
        input_dim: total size of the non-constraint inputs (``z``, or ``z`` and ``a``).
        constraint_dim: size of the constraint representation ``c``.
        out_dim: output size.
        hidden: widths of the hidden layers, all equal (the paper: four of 512).
        constraint_embed: width of the constraint embedding (the public code: 512).
        squash: apply ``tanh`` to the output (actors).

    Examples:
        >>> import torch
        >>> net = ConstraintConditionedMLP(10, 6, 1, hidden=(32, 32), constraint_embed=16)
        >>> net(torch.randn(4, 10), constraint=torch.randn(4, 6)).shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        input_dim: int,
        constraint_dim: int,
        out_dim: int,
        *,
        hidden: Sequence[int] = (512, 512, 512, 512),
        constraint_embed: int = 512,
        squash: bool = False,
    ) -> None:
        super().__init__()
        if not hidden or len(set(hidden)) != 1:
            raise ValueError(
                f"ConstraintConditionedMLP: hidden must be equal widths, got {tuple(hidden)}."
            )
        self.input_dim = input_dim
        self.constraint_encoder = nn.Linear(constraint_dim, constraint_embed)
        self.body = MLP(
            in_features=input_dim + constraint_embed,
            out_features=out_dim,
            num_cells=list(hidden),
            activation_class=nn.SiLU,
            norm_class=nn.LayerNorm,
            norm_kwargs={"normalized_shape": hidden[0]},
        )
        self.squash = squash

    def forward(self, *inputs: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """Outputs for the concatenated ``inputs`` under ``constraint``."""
        out = self.pre_squash(*inputs, constraint=constraint)
        return out.tanh() if self.squash else out

    def pre_squash(self, *inputs: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """The outputs before ``tanh`` (the same as `forward` without ``squash``)."""
        expected = self.constraint_encoder.in_features
        if constraint.shape[-1] != expected:
            raise ValueError(
                f"ConstraintConditionedMLP: the constraint has {constraint.shape[-1]} entries, "
                f"the network was built for {expected}."
            )
        size = sum(part.shape[-1] for part in inputs)
        if size != self.input_dim:
            raise ValueError(
                f"ConstraintConditionedMLP: the inputs have {size} entries in all, the network "
                f"was built for {self.input_dim}."
            )
        return self.body(torch.cat((*inputs, self.constraint_encoder(constraint)), -1))


class _Critic(nn.Module):
    def __init__(self, network: ConstraintConditionedMLP) -> None:
        super().__init__()
        self.network = network

    def forward(
        self, latent: torch.Tensor, action: torch.Tensor, constraint: torch.Tensor
    ) -> torch.Tensor:
        return self.network(latent, action, constraint=constraint)


class _Actor(nn.Module):
    """``tanh`` of the network's output, and optionally that output before the squashing."""

    def __init__(self, network: ConstraintConditionedMLP, *, with_pre_squash: bool) -> None:
        super().__init__()
        self.network = network
        self.with_pre_squash = with_pre_squash

    def forward(
        self, latent: torch.Tensor, constraint: torch.Tensor
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        pre_squash = self.network.pre_squash(latent, constraint=constraint)
        return (pre_squash.tanh(), pre_squash) if self.with_pre_squash else pre_squash.tanh()


def make_constraint_actor(
    latent_dim: int,
    constraint_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = (512, 512, 512, 512),
    constraint_embed: int = 512,
    latent_key: str = "latent",
    constraint_key: str = "constraint",
    action_key: str = "action",
    pre_squash_key: str | None = "action_pre_squash",
) -> TensorDictModule:
    """The actor ``pi(z; c)`` in ``[-1, 1]^action_dim`` as a TensorDict module.

    The action is ``tanh`` of the network's output; that output is also written to
    ``pre_squash_key``, which the losses' ``saturation_penalty`` reads (see
    [`ReachAvoidDDPGLoss`][anysafe_trl.objectives.ReachAvoidDDPGLoss]).

    Args:
        latent_dim: size of ``z``.
        constraint_dim: size of ``c``.
        action_dim: size of the action.
        hidden: hidden widths.
        constraint_embed: width of the constraint embedding.
        latent_key: key of ``z``.
        constraint_key: key of ``c``.
        action_key: key the action is written to.
        pre_squash_key: key the output before ``tanh`` is written to (``None``: not written).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_constraint_actor(12, 12, 2, hidden=(16, 16), constraint_embed=8)
        >>> z, c = torch.randn(5, 12), torch.randn(5, 12)
        >>> out = actor(TensorDict(latent=z, constraint=c, batch_size=[5]))
        >>> out["action"].abs().max() <= 1
        tensor(True)
        >>> torch.equal(out["action"], out["action_pre_squash"].tanh())
        True
    """
    network = ConstraintConditionedMLP(
        latent_dim,
        constraint_dim,
        action_dim,
        hidden=hidden,
        constraint_embed=constraint_embed,
    )
    out_keys = [action_key] if pre_squash_key is None else [action_key, pre_squash_key]
    return TensorDictModule(
        _Actor(network, with_pre_squash=pre_squash_key is not None),
        in_keys=[latent_key, constraint_key],
        out_keys=out_keys,
    )


def make_constraint_critic(
    latent_dim: int,
    constraint_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = (512, 512, 512, 512),
    constraint_embed: int = 512,
    latent_key: str = "latent",
    constraint_key: str = "constraint",
    action_key: str = "action",
) -> ValueOperator:
    """The critic ``Q(z, a; c)`` as a torchrl `ValueOperator`.

    It writes ``"state_action_value"``, the key DDPG and TD3 losses read.

    Args:
        latent_dim: size of ``z``.
        constraint_dim: size of ``c``.
        action_dim: size of the action.
        hidden: hidden widths.
        constraint_embed: width of the constraint embedding.
        latent_key: key of ``z``.
        constraint_key: key of ``c``.
        action_key: key of the action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_constraint_critic(12, 12, 2, hidden=(16, 16), constraint_embed=8)
        >>> td = TensorDict(latent=torch.randn(5, 12), constraint=torch.randn(5, 12),
        ...                 action=torch.rand(5, 2), batch_size=[5])
        >>> critic(td)["state_action_value"].shape
        torch.Size([5, 1])
    """
    network = ConstraintConditionedMLP(
        latent_dim + action_dim, constraint_dim, 1, hidden=hidden, constraint_embed=constraint_embed
    )
    return ValueOperator(_Critic(network), in_keys=[latent_key, action_key, constraint_key])
