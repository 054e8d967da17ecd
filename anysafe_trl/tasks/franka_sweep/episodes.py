"""One scripted sweep episode of the Franka task, as dataset rows."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDict

from anysafe_trl.tasks.franka_sweep.env import FrankaSweepEnv
from anysafe_trl.tasks.franka_sweep.scenes import SWEEP_GOAL_AREA, _stacked_observations
from anysafe_trl.tasks.franka_sweep.sweeper import sweep_action

__all__ = ["SweepEpisodeScript", "simulate_sweep_episode"]


class SweepEpisodeScript:
    """The actions of one dataset episode: a noisy scripted sweep or drifting random actions.

    Scripted episodes follow [`sweep_toward`][anysafe_trl.tasks.franka_sweep.sweep_toward] toward a
    goal drawn in `SWEEP_GOAL_AREA`, with Gaussian noise ``noise_std`` on every action (a
    teleoperator's imprecision). Random episodes draw ``a_t ~ N(m, random_std^2)``, with a drift
    ``m ~ U[-0.5, 0.5]^3`` per episode so the brush travels instead of dithering in place.
    Actions are clipped to ``[-1, 1]``. Every draw comes from ``rng``, in a fixed order: the
    reset seed, the goal, the drift, then one action per step.

    Args:
        rng: source of the reset seed, the goal and the actions.
        scripted: scripted sweep or random actions.
        step_size: the env's ``step_size`` (the sweeper's gains).
        noise_std: action noise of scripted episodes.
        random_std: standard deviation of random actions.

    Examples:
        >>> import numpy as np
        >>> script = SweepEpisodeScript(np.random.default_rng(0), scripted=False)
        >>> obs = {"proprio": np.zeros(3), "object_positions": np.zeros((4, 2))}
        >>> action = script.action(obs)
        >>> action.shape, bool(np.abs(action).max() <= 1.0)
        ((3,), True)
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        scripted: bool,
        step_size: tuple[float, float, float] = (0.02, 0.02, 0.1),
        noise_std: float = 0.3,
        random_std: float = 0.6,
    ) -> None:
        self.rng = rng
        self.scripted = scripted
        self.step_size = step_size
        self.noise_std = noise_std
        self.random_std = random_std
        self.reset_seed = int(rng.integers(2**31))
        self.goal = SWEEP_GOAL_AREA.sample(rng, 1)[0]
        self.drift = rng.uniform(-0.5, 0.5, 3)

    def action(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The next action, from the env's observation (``"proprio"``, ``"object_positions"``)."""
        if self.scripted:
            action = sweep_action(observation, self.goal, self.step_size)
            action = action + self.noise_std * self.rng.standard_normal(3)
        else:
            action = self.drift + self.random_std * self.rng.standard_normal(3)
        return np.clip(action, -1.0, 1.0)


def simulate_sweep_episode(
    env: FrankaSweepEnv,
    steps: int,
    *,
    scripted: bool,
    rng: np.random.Generator,
    noise_std: float = 0.3,
    random_std: float = 0.6,
) -> TensorDict:
    """One episode of the dataset, on one env: the actions of a [`SweepEpisodeScript`][].

    The episode ends early if an object falls off the table.

    Args:
        env: the env (its config decides image size and object count).
        steps: actions per episode.
        scripted: scripted sweep or random actions.
        rng: source of the reset, the goal and the actions.
        noise_std: action noise of scripted episodes.
        random_std: standard deviation of random actions.

    Returns:
        One row per observation (``steps + 1`` unless terminated early): ``"pixels"``
        (``uint8 [3, H, W]``), ``"proprio"``, ``"object_positions"``, ``"object_pixels"``,
        ``"prev_action"`` (zeros on the first row), ``"is_init"``, ``"terminated"``,
        ``"truncated"``, ``"scripted"`` and ``"step"``.
    """
    script = SweepEpisodeScript(
        rng,
        scripted=scripted,
        step_size=env.config.step_size,
        noise_std=noise_std,
        random_std=random_std,
    )
    obs, _ = env.reset(seed=script.reset_seed)
    observations, actions, terminated = [obs], [np.zeros(3)], False
    for _ in range(steps):
        action = script.action(obs)
        obs, _, terminated, _, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        if terminated:
            break
    return _episode_rows(observations, actions, terminated, scripted)


def _episode_rows(
    observations: list[dict[str, np.ndarray]],
    actions: list[np.ndarray],
    terminated: bool,
    scripted: bool,
) -> TensorDict:
    """One episode's rows: the observations with the action that led to each."""
    length = len(observations)
    last = torch.arange(length) == length - 1
    return _stacked_observations(observations).update(
        {
            "prev_action": torch.from_numpy(np.stack(actions)).float(),
            "is_init": (torch.arange(length) == 0).unsqueeze(-1),
            "terminated": (last & terminated).unsqueeze(-1),
            "truncated": (last & (not terminated)).unsqueeze(-1),
            "scripted": torch.full((length,), scripted),
            "step": torch.arange(length),
        }
    )
