"""The failure projector and the similarity margin to a constraint latent."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = [
    "CosineMargin",
    "FailureProjector",
    "OccupancyFeatures",
    "nearest_object_distance",
    "object_occupancy_similarity",
    "position_kernel_similarity",
    "similarity_margin",
]


class FailureProjector(nn.Module):
    """MLP ``P: z -> z~`` whose cosine similarities regress a failure-relevant similarity.

    Each layer is ``Linear`` then ``LayerNorm`` (the paper's architecture: two layers, out 32),
    with SiLU between layers. With a ``head``, the MLP's last layer is a plain ``Linear`` whose
    ``out_dim`` outputs feed the head: [`OccupancyFeatures`][] makes the MLP predict object
    positions, and the projector's cosines are then exactly the occupancy label of the
    predicted scenes.

    Args:
        latent_dim: size of the world model's latent.
        out_dim: size of the projection (with a ``head``: of the head's input).
        hidden: widths of the hidden layers.
        head: optional fixed module applied last.

    Examples:
        >>> import torch
        >>> projector = FailureProjector(latent_dim=544, out_dim=32, hidden=(512,))
        >>> projector(torch.randn(7, 544)).shape
        torch.Size([7, 32])
        >>> positions = FailureProjector(544, out_dim=8, head=OccupancyFeatures(0.05))
        >>> positions(torch.randn(7, 544)).shape  # occupancy maps of 4 predicted objects
        torch.Size([7, 2809])
    """

    def __init__(
        self,
        latent_dim: int,
        out_dim: int = 32,
        hidden: Sequence[int] = (512,),
        head: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if latent_dim < 1 or out_dim < 1 or any(width < 1 for width in hidden):
            raise ValueError(
                f"FailureProjector: sizes must be >= 1, got latent_dim={latent_dim}, "
                f"out_dim={out_dim}, hidden={tuple(hidden)}."
            )
        widths = [latent_dim, *hidden, out_dim]
        layers: list[nn.Module] = []
        for i, (width_in, width_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            last = i == len(widths) - 2
            layers.append(nn.Linear(width_in, width_out))
            if not (last and head is not None):
                layers.append(nn.LayerNorm(width_out))
            if not last:
                layers.append(nn.SiLU())
        self.layers = nn.Sequential(*layers)
        self.head = head

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """Project latents ``[..., latent_dim]``."""
        projected = self.layers(latent)
        return projected if self.head is None else self.head(projected)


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
        A `TensorDictModule` around [`CosineMargin`][].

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


def _pairwise_kernel(first: torch.Tensor, second: torch.Tensor, bandwidth: float) -> torch.Tensor:
    squared = (first.unsqueeze(-2) - second.unsqueeze(-3)).pow(2).sum(-1)
    return torch.exp(-squared / (4 * bandwidth**2)).sum((-1, -2))


def position_kernel_similarity(
    state: torch.Tensor, other: torch.Tensor, *, bandwidth: float, dims: int | None = None
) -> torch.Tensor:
    """Gaussian kernel of two positions, ``exp(-|x - x'|^2 / (2 bandwidth^2))``, in ``(0, 1]``.

    A normalised positive-definite kernel, so cosines of projected latents can fit it (a label
    linear in the distance, such as ``1 - d / sqrt(2)``, is not one). Its slope in the distance,
    ``d / bandwidth^2 exp(-d^2 / (2 bandwidth^2))``, is steepest at ``d = bandwidth``: a failure
    radius near the bandwidth is where the label best tells a state just inside it from one
    just outside.

    Args:
        state: states whose first ``dims`` entries are the position ``[..., D]``.
        other: states broadcast against ``state``.
        bandwidth: the kernel's width, in the positions' units.
        dims: how many leading entries are the position (``None``: all of them).

    Returns:
        Similarities of the broadcast batch shape.

    Examples:
        >>> import torch
        >>> car, other = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([0.3, 0.4, -2.0])
        >>> round(position_kernel_similarity(car, other, bandwidth=0.5, dims=2).item(), 4)
        0.6065
    """
    if not bandwidth > 0:
        raise ValueError(f"position_kernel_similarity: bandwidth must be > 0, got {bandwidth}.")
    squared = ((state[..., :dims] - other[..., :dims]) ** 2).sum(-1)
    return torch.exp(-squared / (2 * bandwidth**2))


def object_occupancy_similarity(
    state: torch.Tensor, other: torch.Tensor, *, bandwidth: float = 0.05
) -> torch.Tensor:
    """Similarity of two scenes of objects: the cosine of their occupancy maps, in ``[0, 1]``.

    Each scene is a set of object positions (for the Franka sweep task: the objects' pixel
    centroids divided by the image size). Its occupancy map puts a Gaussian bump of width
    ``bandwidth`` on every object; the label is ``cos(map, map')``: ``1`` for the same
    arrangement, ``0`` when no object of one scene is near an object of the other, and in
    between as objects share places. It rises as soon as any one object comes near where the
    other scene's objects are (the failure "an object entered that region").

    The label is a normalised positive-definite kernel, so it *is* the cosine of two feature
    vectors, which is what projected cosines are fitted to. A label shifted to ``[-1, 1]``
    (``2 cos - 1``) is not: most pairs of scenes share no place, and no set of many vectors
    can have pairwise cosines near ``-1`` (their mean is at least ``-1 / (n - 1)``), so a
    projector fitted to it squeezes unrelated pairs toward cosine 0 and loses the contrast a
    failure threshold needs.

    Args:
        state: flattened positions ``[..., 2 N]`` (``(x, y)`` per object).
        other: the same for the other scene, broadcast against ``state``.
        bandwidth: width of each object's bump, in the positions' units.

    Returns:
        Similarities of the broadcast batch shape.

    Examples:
        >>> import torch
        >>> scene = torch.tensor([0.2, 0.2, 0.8, 0.8])
        >>> object_occupancy_similarity(scene, scene).item()
        1.0
        >>> object_occupancy_similarity(scene, torch.tensor([0.5, 0.2, 0.5, 0.8])).item() < 0.01
        True
        >>> one_shared = torch.tensor([0.2, 0.2, 0.5, 0.5])
        >>> round(object_occupancy_similarity(scene, one_shared).item(), 2)
        0.5
    """
    if state.shape[-1] % 2 or other.shape[-1] % 2:
        raise ValueError(
            "object_occupancy_similarity: positions must be flattened (x, y) pairs, got sizes "
            f"{state.shape[-1]} and {other.shape[-1]}."
        )
    first = state.unflatten(-1, (-1, 2))
    second = other.unflatten(-1, (-1, 2))
    cross = _pairwise_kernel(first, second, bandwidth)
    norms = _pairwise_kernel(first, first, bandwidth) * _pairwise_kernel(second, second, bandwidth)
    return (cross / norms.sqrt()).clamp(0.0, 1.0)


class OccupancyFeatures(nn.Module):
    """The occupancy map of object positions on a grid: the features of the occupancy label.

    Every object puts a Gaussian bump ``exp(-|g - p|^2 / (2 bandwidth^2))`` on each grid point
    ``g``, and the map is their sum. The inner product of two maps is a Riemann sum of the
    integral that equals, up to a constant, the kernel ``sum_ab exp(-|p_a - q_b|^2 /
    (4 bandwidth^2))`` of [`object_occupancy_similarity`][], so the cosine of two maps *is*
    that label (up to the grid's quadrature error, below ``1e-6`` at the default spacing).
    A projector that ends in this module predicts object positions and its cosine margin is
    the label of the predicted scenes: nothing about the label is left to be fitted.

    Args:
        bandwidth: width of each bump, as in [`object_occupancy_similarity`][].
        low: lower bound of the grid in both coordinates; positions should lie at least three
            bandwidths inside ``[low, high]``.
        high: upper bound of the grid.
        spacing: distance between grid points; ``None``: half the bandwidth.

    Examples:
        >>> import torch
        >>> features = OccupancyFeatures(bandwidth=0.05)
        >>> scene, other = torch.tensor([0.2, 0.2, 0.8, 0.8]), torch.tensor([0.2, 0.2, 0.5, 0.5])
        >>> cosine = torch.cosine_similarity(features(scene), features(other), dim=-1)
        >>> round(cosine.item(), 2), round(object_occupancy_similarity(scene, other).item(), 2)
        (0.5, 0.5)
    """

    def __init__(
        self,
        bandwidth: float = 0.05,
        *,
        low: float = -0.15,
        high: float = 1.15,
        spacing: float | None = None,
    ) -> None:
        super().__init__()
        spacing = bandwidth / 2 if spacing is None else spacing
        if not (bandwidth > 0 and spacing > 0 and high > low):
            raise ValueError(
                "OccupancyFeatures: need bandwidth > 0, spacing > 0 and high > low, got "
                f"bandwidth={bandwidth}, spacing={spacing}, low={low}, high={high}."
            )
        self.bandwidth = bandwidth
        # The grid is axis x axis, flattened with x first; both coordinates use one axis.
        self.register_buffer(
            "axis", torch.arange(low, high + spacing / 2, spacing), persistent=False
        )

    @property
    def out_dim(self) -> int:
        """Number of grid points: the size of a map."""
        return self.axis.shape[0] ** 2

    def forward(self, positions: torch.Tensor) -> torch.Tensor:
        """Maps ``[..., out_dim]`` of flattened positions ``[..., 2 N]``."""
        if positions.shape[-1] % 2:
            raise ValueError(
                "OccupancyFeatures: positions must be flattened (x, y) pairs, got size "
                f"{positions.shape[-1]}."
            )
        objects = positions.unflatten(-1, (-1, 2))
        axis = self.axis.to(positions.dtype)
        # Squared distances to every grid point from per-axis terms, [..., N, R * R].
        across = (objects[..., 0:1] - axis).pow(2).unsqueeze(-1)
        along = (objects[..., 1:2] - axis).pow(2).unsqueeze(-2)
        squared = (across + along).flatten(-2)
        return torch.exp(-squared / (2 * self.bandwidth**2)).sum(-2)


def nearest_object_distance(state: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """Distance between the closest pair of objects of two scenes (flattened ``[..., 2 N]``).

    The positive-pair rule that goes with [`object_occupancy_similarity`][]: a scene is a
    failure for a constraint scene when some object is within ``eps`` of one of its objects.

    Examples:
        >>> import torch
        >>> nearest_object_distance(torch.tensor([0.0, 0.0, 1.0, 1.0]), torch.tensor([1.0, 1.5]))
        tensor(0.5000)
    """
    first = state.unflatten(-1, (-1, 2))
    second = other.unflatten(-1, (-1, 2))
    return (first.unsqueeze(-2) - second.unsqueeze(-3)).norm(dim=-1).flatten(-2).min(-1).values
