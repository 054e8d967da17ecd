"""Rectangular table regions: where a constraint image packs the boxes, and where they are."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TableRegion"]


@dataclass(frozen=True)
class TableRegion:
    """An axis-aligned rectangle on the table, in metres in the robot base frame.

    Args:
        x_min: lower x bound (away from the robot is +x).
        x_max: upper x bound.
        y_min: lower y bound.
        y_max: upper y bound.

    Examples:
        >>> import numpy as np
        >>> corner = TableRegion(0.55, 0.7, 0.1, 0.3)
        >>> corner.contains(np.array([[0.6, 0.2], [0.5, 0.2]]))
        array([ True, False])
        >>> corner.distance(np.array([0.5, 0.2])).round(3)
        np.float64(0.05)
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max):
            raise ValueError(f"TableRegion: need x_min < x_max and y_min < y_max, got {self}.")

    @property
    def centre(self) -> np.ndarray:
        """The rectangle's centre ``(x, y)``."""
        return np.array([(self.x_min + self.x_max) / 2, (self.y_min + self.y_max) / 2])

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Whether points ``[..., 2]`` lie inside (boundary included)."""
        xy = np.asarray(xy)
        return (
            (xy[..., 0] >= self.x_min)
            & (xy[..., 0] <= self.x_max)
            & (xy[..., 1] >= self.y_min)
            & (xy[..., 1] <= self.y_max)
        )

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Euclidean distance of points ``[..., 2]`` to the rectangle (0 inside)."""
        xy = np.asarray(xy)
        dx = np.maximum(np.maximum(self.x_min - xy[..., 0], xy[..., 0] - self.x_max), 0.0)
        dy = np.maximum(np.maximum(self.y_min - xy[..., 1], xy[..., 1] - self.y_max), 0.0)
        return np.hypot(dx, dy)

    def sample(self, rng: np.random.Generator, count: int, margin: float = 0.0) -> np.ndarray:
        """``count`` uniform points ``[count, 2]`` at least ``margin`` inside the boundary."""
        low = np.array([self.x_min + margin, self.y_min + margin])
        high = np.array([self.x_max - margin, self.y_max - margin])
        if np.any(low >= high):
            raise ValueError(f"TableRegion.sample: margin {margin} leaves no room in {self}.")
        return rng.uniform(low, high, size=(count, 2))
