"""The failure projector and the similarity margin to a constraint latent."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["CosineMargin", "FailureProjector", "dubins_position_similarity", "similarity_margin"]


class FailureProjector(nn.Module):
    """MLP ``P: z -> z~`` whose cosine similarities regress a failure-relevant similarity.

    Each layer is ``Linear`` then ``LayerNorm`` (the paper's architecture: two layers, out 32),
    with SiLU between layers.

    Args:
        latent_dim: size of the world model's latent.
        out_dim: size of the projection.
        hidden: widths of the hidden layers.

    Examples:
        >>> import torch
        >>> projector = FailureProjector(latent_dim=544, out_dim=32, hidden=(512,))
        >>> projector(torch.randn(7, 544)).shape
        torch.Size([7, 32])
    """

    def __init__(self, latent_dim: int, out_dim: int = 32, hidden: Sequence[int] = (512,)) -> None:
        super().__init__()
        if latent_dim < 1 or out_dim < 1 or any(width < 1 for width in hidden):
            raise ValueError(
                f"FailureProjector: sizes must be >= 1, got latent_dim={latent_dim}, "
                f"out_dim={out_dim}, hidden={tuple(hidden)}."
            )
        widths = [latent_dim, *hidden, out_dim]
        layers: list[nn.Module] = []
        for i, (width_in, width_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers += [nn.Linear(width_in, width_out), nn.LayerNorm(width_out)]
            if i < len(widths) - 2:
                layers.append(nn.SiLU())
        self.layers = nn.Sequential(*layers)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """Project latents ``[..., latent_dim]`` to ``[..., out_dim]``."""
        return self.layers(latent)


class CosineMargin(nn.Module):
    """Failure margin ``l(z; z_c) = -cos(P(z), P(z_c))`` (low near the constraint).

    Args:
        projector: ``P``; ``nn.Identity()`` gives the paper's no-projector ablation (cosine of
            raw latents) behind the same interface.

    Examples:
        >>> import torch
        >>> margin = CosineMargin(torch.nn.Identity())
        >>> margin(torch.tensor([[1.0, 0.0]]), torch.tensor([[2.0, 0.0]]))
        tensor([[-1.]])
    """

    def __init__(self, projector: nn.Module) -> None:
        super().__init__()
        self.projector = projector

    def forward(self, latent: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """Margins ``[..., 1]`` of latents to constraint latents (broadcast)."""
        return -F.cosine_similarity(
            self.projector(latent), self.projector(constraint), dim=-1
        ).unsqueeze(-1)


def similarity_margin(
    projector: nn.Module,
    *,
    latent_key: str = "latent",
    constraint_key: str = "constraint_latent",
    out_key: str = "margin",
) -> TensorDictModule:
    """A TensorDict module that reads a latent and a constraint latent and writes the margin.

    Args:
        projector: the failure projector (or ``nn.Identity()``).
        latent_key: key of the current latent.
        constraint_key: key of the constraint latent.
        out_key: key the margin is written to.

    Returns:
        A :class:`~tensordict.nn.TensorDictModule` around :class:`CosineMargin`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = similarity_margin(torch.nn.Identity())
        >>> ones = torch.ones(3, 4)
        >>> td = TensorDict(latent=ones, constraint_latent=2 * ones, batch_size=[3])
        >>> module(td)["margin"].squeeze(-1)
        tensor([-1., -1., -1.])
    """
    return TensorDictModule(
        CosineMargin(projector), in_keys=[latent_key, constraint_key], out_keys=[out_key]
    )


def dubins_position_similarity(state: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """Ground-truth similarity ``clip(1 - |xy - xy'| / sqrt(2), -1, 1)`` of Dubins states.

    Args:
        state: ``(x, y, theta)`` of shape ``[..., 3]``.
        other: states broadcast against ``state``.

    Returns:
        Similarities of the broadcast batch shape.

    Examples:
        >>> import torch
        >>> dubins_position_similarity(torch.tensor([0.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 3.0]))
        tensor(0.)
    """
    distance = (state[..., :2] - other[..., :2]).norm(dim=-1)
    return (1 - distance / 2**0.5).clamp(-1.0, 1.0)
