"""Reference avoid value of the Dubins car from ``hj_reachability`` (JAX), for checking our solver.

The car has state ``(x, y, theta)`` and dynamics ``x' = v cos(theta)``, ``y' = v sin(theta)``,
``theta' = u`` with ``|u| <= max_turn_rate``; the control keeps the car out of the disk of radius
``eps`` at the origin, and there is no disturbance. The margin is
``l(x, y) = sqrt(x^2 + y^2) - eps`` and the value is ``V = max_u min_t l`` over the horizon.

Requires the optional ``jax`` and ``hj-reachability`` packages; this module imports them at load
time, so import it only where they are installed.
"""

from __future__ import annotations

import hj_reachability as hj
import jax.numpy as jnp
import numpy as np


class DubinsCar(hj.ControlAndDisturbanceAffineDynamics):
    """Dubins car at constant speed whose turn rate maximises the value; no disturbance.

    ``hj.systems.DubinsCarCAvoid`` is the relative pursuer-evader model ``Air3d``, not this car.

    Args:
        speed: Forward speed ``v``.
        max_turn_rate: Bound on the turn rate ``|u|``.
    """

    def __init__(self, speed: float = 1.0, max_turn_rate: float = 1.25) -> None:
        self.speed, self.max_turn_rate = float(speed), float(max_turn_rate)
        bound = jnp.array([self.max_turn_rate])
        control_space = hj.sets.Box(-bound, bound)
        disturbance_space = hj.sets.Box(jnp.zeros(1), jnp.zeros(1))
        super().__init__("max", "min", control_space, disturbance_space)

    def open_loop_dynamics(self, state, time):
        """Drift ``f(x) = (v cos(theta), v sin(theta), 0)``."""
        theta = state[2]
        return jnp.array([self.speed * jnp.cos(theta), self.speed * jnp.sin(theta), 0.0])

    def control_jacobian(self, state, time):
        """Control enters the heading rate only."""
        return jnp.array([[0.0], [0.0], [1.0]])

    def disturbance_jacobian(self, state, time):
        """No disturbance."""
        return jnp.zeros((3, 1))


def hj_dubins_avoid_value(
    extent: float,
    num_xy: int,
    num_theta: int,
    eps: float,
    speed: float = 1.0,
    max_turn_rate: float = 1.25,
    horizon: float = 3.0,
) -> np.ndarray:
    """Avoid value ``V = max_u min_t l`` of the Dubins car, solved backwards over ``horizon``.

    Uses ``hj_reachability``'s default accuracy (WENO5 in space, third-order TVD Runge-Kutta in
    time) in JAX's default float32. Each call compiles afresh, since the solver settings hold
    ``l`` in a closure.

    Args:
        extent: Half-width of the square ``[-extent, extent]^2`` in ``x`` and ``y``.
        num_xy: Number of nodes along ``x`` and along ``y``, both ends included.
        num_theta: Number of heading nodes ``-pi + 2 pi k / num_theta``, periodic.
        eps: Radius of the failure disk centred at the origin.
        speed: Forward speed ``v``.
        max_turn_rate: Bound on the turn rate ``|u|``.
        horizon: Time horizon ``T`` in seconds; large enough horizons approach the
            infinite-horizon value.

    Returns:
        Array of shape ``[num_xy, num_xy, num_theta]`` indexed ``[x, y, theta]``; negative values
        mark states from which the disk cannot be avoided within ``horizon``.
    """
    # hj.Grid places nodes with jnp.linspace(lo, hi, n), and for periodic dimensions it passes
    # endpoint=False. So the box [-extent, extent] gives x and y nodes at
    # linspace(-extent, extent, num_xy), and [-pi, pi) gives theta nodes at -pi + 2 pi k / num_theta
    # with theta = pi identified with -pi: the requested nodes exactly, no shift needed.
    domain = hj.sets.Box(jnp.array([-extent, -extent, -np.pi]), jnp.array([extent, extent, np.pi]))
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        domain, (num_xy, num_xy, num_theta), periodic_dims=2
    )
    margin = jnp.linalg.norm(grid.states[..., :2], axis=-1) - eps
    # Taking min(V, l) after every Runge-Kutta step imposes V <= l, the avoid condition of the
    # variational inequality min(l - V, dV/dt + H) = 0. The package's other option,
    # hamiltonian_postprocessor=hj.solver.backwards_reachable_tube (dV/dt + min(0, H) = 0), has
    # the same exact solution for this time-invariant l but was less accurate here: it drifts below
    # min l = -eps inside the disk and misplaces the zero level set at more nodes.
    settings = hj.SolverSettings.with_accuracy(
        "very_high", value_postprocessor=lambda time, value: jnp.minimum(value, margin)
    )
    value = hj.step(
        settings, DubinsCar(speed, max_turn_rate), grid, 0.0, margin, -horizon, progress_bar=False
    )
    return np.asarray(value)
