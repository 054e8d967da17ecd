"""The Dubins task's labels: for the projector, the calibration's pairs and a latent probe."""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["dubins_position_similarity", "dubins_positions_within", "dubins_probe_targets"]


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


def dubins_positions_within(eps: float) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The similar-pair rule of Dubins' calibration: true positions closer than ``eps``.

    Args:
        eps: the similarity radius.

    Returns:
        ``similar(state, other) -> bool`` on ``(x, y, theta)`` states (headings ignored).

    Examples:
        >>> import torch
        >>> similar = dubins_positions_within(0.5)
        >>> similar(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.3, 0.0, 3.0]]))
        tensor([True])
    """
    if not eps > 0:
        raise ValueError(f"dubins_positions_within: eps must be positive, got {eps}.")

    def similar(state: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        return (state[..., :2] - other[..., :2]).norm(dim=-1) < eps

    return similar


def dubins_probe_targets(state: torch.Tensor) -> torch.Tensor:
    """``(x, y, cos theta, sin theta)`` of Dubins states.

    Args:
        state: ``(x, y, theta)`` of shape ``[..., 3]``.

    Returns:
        Targets of shape ``[..., 4]``.

    Examples:
        >>> import torch
        >>> dubins_probe_targets(torch.tensor([[1.0, 2.0, 0.0]]))
        tensor([[1., 2., 1., 0.]])
    """
    return torch.stack((state[..., 0], state[..., 1], state[..., 2].cos(), state[..., 2].sin()), -1)
