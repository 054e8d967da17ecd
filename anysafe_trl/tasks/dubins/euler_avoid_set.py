"""The exact avoid set of the Dubins env's own Euler dynamics, on a grid."""

from __future__ import annotations

import math

import torch

from anysafe_trl.tasks.dubins.ground_truth import AvoidSet

__all__ = ["EulerAvoidSet"]


class EulerAvoidSet(AvoidSet):
    """Avoid set of a disk for the Euler-stepped car of [`DubinsCarEnv`][].

    [`DubinsAvoidSet`][] solves the continuous-time car; the env moves by Euler steps of
    ``dt`` that use the heading before the step, which needs a little more room to turn away
    (heading straight at a disk of radius 0.5 with the default parameters: 1.050 m against
    1.025 m). This set answers for the env's own dynamics, state by state, with no grid:
    from each state it tries the escape manoeuvres "turn at the largest rate to one side for
    ``k`` steps, then drive straight", for both sides and every ``k`` up to one full turn, and
    scores each by its smallest distance to the centre over the visited step states (the
    straight part in closed form). The value is the best of these minus ``eps``; a state is
    safe when it is positive, as the env's failure is ``|xy - centre| <= eps`` at a step.

    For a disk, turning away as hard as possible first is how the car escapes, so the sign of
    the value is the true one. ``benchmarks/ground_truth_discretisation.py`` checks it: no
    random piecewise-constant action sequence escapes from a state this set calls unsafe, and
    with a small ``dt`` its labels agree with the continuous-time solve up to that solve's grid
    error. Where the value is large the manoeuvres need not be optimal: there it is a lower
    bound of the best smallest distance.

    Args:
        eps: radius of the disk.
        speed: forward speed of the car.
        dt: the Euler time step.
        max_turn_rate: largest turn rate.

    Examples:
        >>> import torch
        >>> truth = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
        >>> head_on = torch.tensor([[-1.04, 0.0, 0.0], [-1.06, 0.0, 0.0]])
        >>> truth.is_safe(head_on, torch.zeros(2)).tolist()  # the Euler car needs 1.050 m
        [False, True]
    """

    def __init__(self, eps: float, *, speed: float, dt: float, max_turn_rate: float) -> None:
        for name, number in (
            ("eps", eps),
            ("speed", speed),
            ("dt", dt),
            ("max_turn_rate", max_turn_rate),
        ):
            if not (isinstance(number, int | float) and math.isfinite(number) and number > 0):
                raise ValueError(f"EulerAvoidSet: {name} must be positive, got {number}.")
        super().__init__(eps)
        self.speed = speed
        self.dt = dt
        self.max_turn_rate = max_turn_rate
        self.turn_steps = math.ceil(2 * math.pi / (max_turn_rate * dt))

    @torch.no_grad()
    def value(self, states: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """The best smallest distance to the disk over the escape manoeuvres, minus ``eps``.

        Args:
            states: ``(x, y, theta)`` of shape ``[*batch, 3]``.
            centres: disk centres ``[*batch, 2]``, broadcast against ``states``' batch.

        Returns:
            The value, shaped like the broadcast batch, in ``states``' dtype; positive where the
            car can avoid the disk forever.

        Raises:
            ValueError: a shape is wrong, or a state or centre is not finite.
        """
        if states.shape[-1:] != (3,) or centres.shape[-1:] != (2,):
            raise ValueError(
                "EulerAvoidSet: states must have shape [..., 3] and centres [..., 2], got "
                f"{tuple(states.shape)} and {tuple(centres.shape)}."
            )
        if not (torch.isfinite(states).all() and torch.isfinite(centres).all()):
            raise ValueError("EulerAvoidSet: states or centres contain NaN or inf.")
        relative = states[..., :2].double() - centres.double()
        theta = states[..., 2].double().expand(relative.shape[:-1])
        step = self.speed * self.dt
        # Every manoeuvre at once: k turning steps to one side (k = 0 .. turn_steps), then
        # straight. Axis -2 of the [..., 2 sides, k] tensors below is the side.
        turned = torch.arange(self.turn_steps + 1, dtype=torch.float64)
        sides = torch.tensor([-1.0, 1.0], dtype=torch.float64)[:, None]
        heading = theta[..., None, None] + sides * self.max_turn_rate * self.dt * turned
        direction = torch.stack((heading.cos(), heading.sin()), -1)  # [..., 2, k + 1, 2]
        # the position after k turning steps: the start plus the first k step vectors
        moved = torch.cumsum(step * direction, -2)
        position = torch.cat((torch.zeros_like(moved[..., :1, :]), moved[..., :-1, :]), -2)
        position = relative[..., None, None, :] + position
        # smallest distance over the turning part, up to and including step k's start
        closest = torch.cummin(position.norm(dim=-1), -1).values
        straight = _closest_straight_step(position, direction, step)
        best = torch.minimum(closest, straight).amax((-2, -1))
        return (best - self.eps).to(states.dtype)


def _closest_straight_step(
    position: torch.Tensor, direction: torch.Tensor, step: float
) -> torch.Tensor:
    """``min_{n >= 1} |position + n step direction|``: the nearest step of a straight drive."""
    along = -(position * direction).sum(-1) / step  # the continuous minimiser, in steps
    nearest = [
        (position + (count.clamp(min=1.0) * step).unsqueeze(-1) * direction).norm(dim=-1)
        for count in (along.floor(), along.ceil())
    ]
    return torch.minimum(*nearest)
