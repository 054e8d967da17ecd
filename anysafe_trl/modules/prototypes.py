"""Prototype constraints (k-means centres of latents), for the paper's Z x P ablation."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["NearestPrototype", "kmeans_prototypes"]


def kmeans_prototypes(
    latents: torch.Tensor, k: int, *, iterations: int = 50, seed: int = 0
) -> torch.Tensor:
    """K-means centres of latents (Lloyd's algorithm from a k-means++ start).

    Args:
        latents: ``[N, D]`` latents.
        k: number of prototypes (the paper used 9).
        iterations: Lloyd iterations.
        seed: seed of the initialisation.

    Returns:
        The ``[k, D]`` centres.

    Examples:
        >>> import torch
        >>> points = torch.cat((torch.zeros(50, 2), torch.ones(50, 2) * 5))
        >>> kmeans_prototypes(points, 2).sort(0).values
        tensor([[0., 0.],
                [5., 5.]])
    """
    if latents.ndim != 2 or not 1 <= k <= latents.shape[0]:
        raise ValueError(
            "kmeans_prototypes: need latents [N, D] with 1 <= k <= N, "
            f"got {tuple(latents.shape)} and k={k}."
        )
    generator = torch.Generator().manual_seed(seed)
    points = latents.float()
    centres = points[torch.randint(len(points), (1,), generator=generator)]
    while len(centres) < k:  # k-means++: far points are likelier new centres
        distance = torch.cdist(points, centres).amin(1).pow(2)
        centres = torch.cat(
            (centres, points[torch.multinomial(distance + 1e-12, 1, generator=generator)])
        )
    for _ in range(iterations):
        assignment = torch.cdist(points, centres).argmin(1)
        counts = torch.bincount(assignment, minlength=k).unsqueeze(1)
        sums = torch.zeros_like(centres).index_add_(0, assignment, points)
        # an empty cluster keeps its centre
        centres = torch.where(counts > 0, sums / counts.clamp(min=1), centres)
    return centres


class NearestPrototype(nn.Module):
    """Map constraint latents to their nearest prototype (runtime conditioning of Z x P).

    Args:
        prototypes: ``[k, D]`` centres, for example from [`kmeans_prototypes`][].

    Examples:
        >>> import torch
        >>> nearest = NearestPrototype(torch.tensor([[0.0, 0.0], [5.0, 5.0]]))
        >>> nearest(torch.tensor([[4.0, 4.5], [0.5, -1.0]]))
        tensor([[5., 5.],
                [0., 0.]])
    """

    def __init__(self, prototypes: torch.Tensor) -> None:
        super().__init__()
        if prototypes.ndim != 2:
            raise ValueError(
                f"NearestPrototype: prototypes must be [k, D], got {tuple(prototypes.shape)}."
            )
        self.register_buffer("prototypes", prototypes.detach().clone())

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """The nearest prototype of each latent ``[..., D]``."""
        flat = latent.reshape(-1, latent.shape[-1])
        index = torch.cdist(flat.to(self.prototypes.dtype), self.prototypes).argmin(-1)
        return self.prototypes[index].reshape(latent.shape)
