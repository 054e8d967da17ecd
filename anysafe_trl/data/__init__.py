"""Offline datasets: on-disk storage and replay buffers of episode windows."""

from anysafe_trl._moved import moved_to
from anysafe_trl.data.offline import (
    DatasetError,
    OfflineDataset,
    window_replay_buffer,
    write_offline_dataset,
)

__all__ = ["DatasetError", "OfflineDataset", "window_replay_buffer", "write_offline_dataset"]

# The Dubins collection now lives in anysafe_trl.tasks.dubins.
__getattr__ = moved_to(
    __name__, "anysafe_trl.tasks.dubins", ["collect_dubins_dataset", "simulate_dubins_episodes"]
)
