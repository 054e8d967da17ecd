"""Gymnasium registration of the library's gymnasium envs (without importing their physics)."""

from __future__ import annotations

__all__ = ["FRANKA_SWEEP_ID", "register_envs"]

FRANKA_SWEEP_ID = "anysafe_trl/FrankaSweep-v0"


def register_envs() -> None:
    """Register ``anysafe_trl/FrankaSweep-v0`` (100-step episodes) if gymnasium is installed.

    Called when `anysafe_trl.envs` is imported; calling it again does nothing.

    Examples:
        >>> import gymnasium as gym
        >>> register_envs()
        >>> gym.spec(FRANKA_SWEEP_ID).max_episode_steps
        100
    """
    try:
        import gymnasium
    except ImportError:
        return
    if FRANKA_SWEEP_ID not in gymnasium.registry:
        gymnasium.register(
            id=FRANKA_SWEEP_ID,
            entry_point="anysafe_trl.tasks.franka_sweep.env:FrankaSweepEnv",
            max_episode_steps=100,
        )
