"""Offline datasets: on-disk storage, replay buffers of episode windows, Dubins collection."""

from anysafe_trl.data.dubins import collect_dubins_dataset, simulate_dubins_episodes
from anysafe_trl.data.offline import (
    DatasetError,
    OfflineDataset,
    window_replay_buffer,
    write_offline_dataset,
)

__all__ = [
    "DatasetError",
    "OfflineDataset",
    "collect_dubins_dataset",
    "simulate_dubins_episodes",
    "window_replay_buffer",
    "write_offline_dataset",
]
