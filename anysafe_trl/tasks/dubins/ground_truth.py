"""Ground truth of the Dubins benchmark: the avoid set of a disk, solved on a grid in torch."""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from anysafe_trl.checkpoints import CheckpointError, load_checkpoint, save_checkpoint

__all__ = ["AvoidGrid", "AvoidSet", "DubinsAvoidSet"]

_CHECKPOINT_KIND = "dubins_avoid_set"


@dataclass(frozen=True)
class AvoidGrid:
    """Grid of the avoid-set solve: a disk at the origin, relative positions in a padded square.

    Nodes: ``x`` and ``y`` at ``linspace(-extent, extent, num_xy)``; headings at
    ``-pi + 2 pi k / num_theta`` (periodic).

    Args:
        extent: half side of the solved square of relative positions ``xy - centre``.
        num_xy: nodes per position axis.
        num_theta: nodes on the periodic heading axis.

    Examples:
        >>> AvoidGrid(extent=2.5, num_xy=201).spacing
        0.025
    """

    extent: float = 2.5
    num_xy: int = 201
    num_theta: int = 72

    def __post_init__(self) -> None:
        if not (math.isfinite(self.extent) and self.extent > 0):
            raise ValueError(f"AvoidGrid: extent must be positive, got {self.extent}.")
        if not isinstance(self.num_xy, int) or self.num_xy < 11:
            raise ValueError(f"AvoidGrid: num_xy must be an int >= 11, got {self.num_xy!r}.")
        if not isinstance(self.num_theta, int) or self.num_theta < 8:
            raise ValueError(f"AvoidGrid: num_theta must be an int >= 8, got {self.num_theta!r}.")

    @property
    def spacing(self) -> float:
        """Distance between neighbouring position nodes."""
        return 2 * self.extent / (self.num_xy - 1)

    def nodes(self, device: torch.device | str | None = None) -> tuple[torch.Tensor, ...]:
        """The node coordinates ``(x, y, theta)`` as 1-D tensors."""
        xy = torch.linspace(
            -self.extent, self.extent, self.num_xy, dtype=torch.float64, device=device
        )
        k = torch.arange(self.num_theta, dtype=torch.float64, device=device)
        return xy, xy.clone(), -math.pi + 2 * math.pi * k / self.num_theta


class AvoidSet(ABC):
    """A ground-truth avoid set of a disk: a safety value and the label it gives.

    Subclasses give [`value`][], positive where the car can avoid the disk of radius
    `eps` forever; [`is_safe`][] is its sign.

    Args:
        eps: radius of the disk.
    """

    def __init__(self, eps: float) -> None:
        self.eps = eps

    @abstractmethod
    def value(self, states: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """The safety value of ``(x, y, theta)`` states ``[*batch, 3]``, shaped ``[*batch]``.

        Args:
            states: the states.
            centres: disk centres ``[*batch, 2]``, broadcast against ``states``' batch.
        """

    def is_safe(self, states: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """Ground-truth label: ``True`` where the car can avoid the disk forever (``V > 0``).

        Args:
            states: ``(x, y, theta)`` of shape ``[*batch, 3]``.
            centres: disk centres ``[*batch, 2]``.

        Returns:
            A boolean tensor of shape ``[*batch]``.
        """
        return self.value(states, centres) > 0


class DubinsAvoidSet(AvoidSet):
    """Infinite-horizon avoid set of a disk for the Dubins car, and its safety value.

    ``V(s) = max_u min_t l(s_t)`` with ``l = |xy - centre| - eps``: the car can avoid the disk
    forever from ``s`` if and only if ``V(s) > 0``. [`solve`][] computes ``V`` for a disk at
    the origin by semi-Lagrangian value iteration, ``V <- min(l, max_u V(f(s, u)))``, over one
    time step ``tau = dtheta / max_turn_rate`` in which ``u`` in ``{-u_max, 0, u_max}`` moves the
    car along an exact arc and the heading by exactly one node, so only the position needs
    (bilinear) interpolation. Iteration stops when no node changes by more than ``tolerance``.

    The set is translation invariant, so one solve answers every centre: [`value`][] looks up
    the relative state ``(xy - centre, theta)`` by trilinear interpolation. A car that leaves the
    solved square is counted as safe from there on, which is exact for the sign of ``V`` as long
    as ``extent > eps + 2 R`` (``R = speed / max_turn_rate``, the turning radius): from that far
    away, a car can always turn away. The constructor checks it.

    Args:
        values: ``V`` on the grid (float32), shaped ``[num_theta, num_xy (y), num_xy (x)]``.
        eps: radius of the disk.
        speed: forward speed of the car.
        max_turn_rate: largest turn rate.
        grid: the grid of ``values``.
        info: how the solve went (iterations, last change, seconds).

    Examples:
        >>> import torch
        >>> truth = DubinsAvoidSet.solve(0.5, grid=AvoidGrid(2.4, 49, 24))
        >>> centre = torch.tensor([0.2, 0.0])
        >>> # heading straight at the disk from 0.7 m (closer than 1.025 m): unavoidable
        >>> truth.is_safe(torch.tensor([[-0.5, 0.0, 0.0]]), centre).item()
        False
        >>> truth.is_safe(torch.tensor([[1.0, 0.0, 0.0]]), centre).item()  # driving away
        True
    """

    def __init__(
        self,
        values: torch.Tensor,
        *,
        eps: float,
        speed: float = 1.0,
        max_turn_rate: float = 1.25,
        grid: AvoidGrid,
        info: dict[str, Any] | None = None,
    ) -> None:
        _check_problem(eps, speed, max_turn_rate, grid)
        expected = (grid.num_theta, grid.num_xy, grid.num_xy)
        if values.shape != expected:
            raise ValueError(
                f"DubinsAvoidSet: values must have shape {expected}, got {tuple(values.shape)}."
            )
        self.values = values
        super().__init__(eps)
        self.speed = speed
        self.max_turn_rate = max_turn_rate
        self.grid = grid
        self.info = dict(info or {})
        # The heading axis padded with its first slice, so that interpolation wraps around.
        self._wrapped = torch.cat((values, values[:1]), 0)[None, None].float()

    @property
    def parameters(self) -> dict[str, Any]:
        """The parameters that define this solve (the cache key)."""
        tolerance = self.info.get("tolerance")
        return _parameters(self.eps, self.speed, self.max_turn_rate, self.grid, tolerance)

    @classmethod
    def solve(
        cls,
        eps: float,
        *,
        speed: float = 1.0,
        max_turn_rate: float = 1.25,
        grid: AvoidGrid | None = None,
        tolerance: float = 1e-6,
        max_iterations: int = 5000,
        device: torch.device | str | None = None,
        progress: bool = False,
    ) -> DubinsAvoidSet:
        """Solve the avoid set of a disk of radius ``eps`` at the origin.

        Args:
            eps: radius of the disk.
            speed: forward speed of the car.
            max_turn_rate: largest turn rate.
            grid: the grid; [`AvoidGrid`][] defaults when ``None``.
            tolerance: stop when the largest change of ``V`` in one iteration is at most this.
            max_iterations: give up (with an error) after this many iterations.
            device: device of the solve.
            progress: show a tqdm bar of iterations.

        Returns:
            The solved set; ``info`` records ``iterations``, ``last_change`` and ``seconds``.

        Raises:
            RuntimeError: the iteration did not converge within ``max_iterations``.
        """
        grid = grid if grid is not None else AvoidGrid()
        _check_problem(eps, speed, max_turn_rate, grid)
        if not tolerance > 0:
            raise ValueError(f"DubinsAvoidSet.solve: tolerance must be positive, got {tolerance}.")
        start = time.perf_counter()
        x, y, theta = grid.nodes(device)
        margin = torch.hypot(x[None, None, :], y[None, :, None]) - eps  # [1, y, x]
        margin = margin.expand(grid.num_theta, -1, -1)
        step = (2 * math.pi / grid.num_theta) / max_turn_rate
        moves = [
            _Move(grid, theta, speed, turn, step, eps)
            for turn in (-max_turn_rate, 0.0, max_turn_rate)
        ]
        value, iterations, change = margin.clone(), 0, math.inf
        with tqdm(desc="avoid-set iterations", disable=not progress) as bar:
            while change > tolerance:
                if iterations == max_iterations:
                    raise RuntimeError(
                        f"DubinsAvoidSet.solve did not converge in {max_iterations} iterations "
                        f"(last change {change:.3e} > tolerance {tolerance})."
                    )
                best = torch.stack([move(value) for move in moves]).amax(0)
                new_value = torch.minimum(margin, best)
                change = (new_value - value).abs().max().item()
                value, iterations = new_value, iterations + 1
                bar.update()
                bar.set_postfix(change=f"{change:.2e}")
        info = {
            "iterations": iterations,
            "last_change": change,
            "tolerance": tolerance,
            "time_step": step,
            "seconds": time.perf_counter() - start,
        }
        return cls(
            value.float(), eps=eps, speed=speed, max_turn_rate=max_turn_rate, grid=grid, info=info
        )

    def value(self, states: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """The safety value of states with respect to disks at ``centres``.

        Args:
            states: ``(x, y, theta)`` of shape ``[*batch, 3]``.
            centres: disk centres ``[*batch, 2]``, broadcast against ``states``' batch.

        Returns:
            ``V`` of shape ``[*batch]``; positive means the car can avoid the disk forever.

        Raises:
            ValueError: a state is not finite, or a relative position falls outside the solved
                square.
        """
        if states.shape[-1:] != (3,):
            raise ValueError(
                f"DubinsAvoidSet: states must have shape [..., 3], got {tuple(states.shape)}."
            )
        if centres.shape[-1:] != (2,):
            raise ValueError(
                f"DubinsAvoidSet: centres must have shape [..., 2], got {tuple(centres.shape)}."
            )
        if not (torch.isfinite(states).all() and torch.isfinite(centres).all()):
            raise ValueError("DubinsAvoidSet: states or centres contain NaN or inf.")
        device = self.values.device
        relative = states[..., :2].to(device) - centres.to(device)
        theta = states[..., 2].to(device).expand(relative.shape[:-1])
        extent = self.grid.extent
        if relative.abs().max() > extent:
            raise ValueError(
                f"DubinsAvoidSet: a state lies {relative.abs().max().item():.3f} from its centre "
                f"along an axis, outside the solved square of half side {extent}; solve with a "
                "larger AvoidGrid.extent or query centres closer to the states."
            )
        wrapped = torch.remainder(theta + math.pi, 2 * math.pi)  # [0, 2 pi)
        # align_corners=True maps -1 and +1 to the first and last node of each axis.
        coords = torch.stack(
            (relative[..., 0] / extent, relative[..., 1] / extent, wrapped / math.pi - 1), -1
        )
        sampled = F.grid_sample(
            self._wrapped,
            coords.reshape(1, -1, 1, 1, 3).float(),
            mode="bilinear",
            align_corners=True,
        )
        return sampled.reshape(relative.shape[:-1]).to(states.dtype)

    def save(self, path: str | os.PathLike) -> None:
        """Write the solved set to ``path`` atomically, as a library checkpoint."""
        payload = {"parameters": self.parameters, "info": self.info, "values": self.values.cpu()}
        save_checkpoint(path, _CHECKPOINT_KIND, payload)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        *,
        expect: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
    ) -> DubinsAvoidSet:
        """Read a set written by [`save`][].

        Args:
            path: the file.
            expect: parameters it must have been solved with (as in [`parameters`][]).
            device: device of the loaded values.

        Raises:
            CheckpointError: the file is missing, truncated, not a solved avoid set, or was
                solved with other parameters than ``expect``.
        """
        payload = load_checkpoint(path, _CHECKPOINT_KIND)
        parameters = payload["parameters"]
        if expect is not None and parameters != expect:
            raise CheckpointError(
                f"{path} was solved with {parameters}, not the requested {expect}."
            )
        return cls(
            payload["values"].to(device),
            eps=parameters["eps"],
            speed=parameters["speed"],
            max_turn_rate=parameters["max_turn_rate"],
            grid=AvoidGrid(**parameters["grid"]),
            info=payload["info"],
        )

    @staticmethod
    def cache_path(cache_dir: str | os.PathLike, eps: float, **problem: Any) -> Path:
        """The file under ``cache_dir`` that [`cached`][] keeps this problem's solve in.

        Args:
            cache_dir: folder of cached solves.
            eps: radius of the disk.
            **problem: ``speed``, ``max_turn_rate``, ``grid`` and ``tolerance``, as
                [`solve`][] takes them (its defaults where left out).

        Examples:
            >>> DubinsAvoidSet.cache_path("cache", 0.5).name.startswith("dubins_avoid_")
            True
        """
        parameters = _problem_parameters(eps, **problem)
        key = hashlib.sha1(json.dumps(parameters, sort_keys=True).encode()).hexdigest()[:16]
        return Path(cache_dir) / f"dubins_avoid_{key}.pt"

    @classmethod
    def cached(
        cls,
        cache_dir: str | os.PathLike,
        eps: float,
        *,
        device: torch.device | str | None = None,
        progress: bool = False,
        **problem: Any,
    ) -> DubinsAvoidSet:
        """Load the set for these parameters from ``cache_dir``, solving and saving it if absent.

        The file name is a hash of the parameters (tolerance included), so different problems
        never collide; a file that exists but cannot be read raises rather than being silently
        replaced.

        Args:
            cache_dir: folder of cached solves.
            eps: radius of the disk.
            device: device of the solve and of the returned values.
            progress: show a tqdm bar if a solve is needed.
            **problem: ``speed``, ``max_turn_rate``, ``grid`` and ``tolerance``, as
                [`solve`][] takes them (its defaults where left out).
        """
        path = cls.cache_path(cache_dir, eps, **problem)
        if path.exists():
            return cls.load(path, expect=_problem_parameters(eps, **problem), device=device)
        solved = cls.solve(eps, **problem, device=device, progress=progress)
        solved.save(path)
        return solved


def _problem_parameters(
    eps: float,
    *,
    speed: float = 1.0,
    max_turn_rate: float = 1.25,
    grid: AvoidGrid | None = None,
    tolerance: float = 1e-6,
) -> dict:
    """The parameters a solve is keyed and checked on, with `DubinsAvoidSet.solve`'s defaults."""
    grid = grid if grid is not None else AvoidGrid()
    return _parameters(eps, speed, max_turn_rate, grid, tolerance)


def _parameters(
    eps: float, speed: float, max_turn_rate: float, grid: AvoidGrid, tolerance: float
) -> dict[str, Any]:
    return {
        "eps": eps,
        "speed": speed,
        "max_turn_rate": max_turn_rate,
        "grid": asdict(grid),
        "tolerance": tolerance,
    }


class _Move:
    """``V(f(s, u))`` on every node for one constant turn rate ``u`` held for one time step."""

    def __init__(
        self,
        grid: AvoidGrid,
        theta: torch.Tensor,
        speed: float,
        turn: float,
        step: float,
        eps: float,
    ) -> None:
        self.shift = round(turn * step / (2 * math.pi / grid.num_theta))  # heading nodes moved
        if turn == 0.0:
            dx, dy = speed * step * theta.cos(), speed * step * theta.sin()
        else:
            radius = speed / turn
            dx = radius * (torch.sin(theta + turn * step) - theta.sin())
            dy = radius * (theta.cos() - torch.cos(theta + turn * step))
        x, y, _ = grid.nodes(theta.device)
        next_x = x[None, None, :] + dx[:, None, None]  # [theta, 1, x]
        next_y = y[None, :, None] + dy[:, None, None]  # [theta, y, 1]
        next_x, next_y = torch.broadcast_tensors(next_x, next_y)
        self.points = torch.stack((next_x, next_y), -1) / grid.extent  # [theta, y, x, 2]
        self.outside = self.points.abs().amax(-1) > 1
        self.margin_outside = torch.hypot(next_x, next_y) - eps

    def __call__(self, value: torch.Tensor) -> torch.Tensor:
        after_turn = value.roll(-self.shift, dims=0)  # slice k holds the value at heading k + shift
        sampled = F.grid_sample(
            after_turn.unsqueeze(1), self.points, mode="bilinear", align_corners=True
        ).squeeze(1)
        return torch.where(self.outside, self.margin_outside, sampled)


def _check_problem(eps: float, speed: float, max_turn_rate: float, grid: AvoidGrid) -> None:
    for name, number in (("eps", eps), ("speed", speed), ("max_turn_rate", max_turn_rate)):
        if not (isinstance(number, int | float) and math.isfinite(number) and number > 0):
            raise ValueError(f"DubinsAvoidSet: {name} must be positive, got {number}.")
    reach = eps + 2 * speed / max_turn_rate
    if grid.extent <= reach:
        raise ValueError(
            f"DubinsAvoidSet: grid extent {grid.extent} must exceed eps + 2 * turning radius = "
            f"{reach:.3f}, or the square's border would change which states are safe."
        )
