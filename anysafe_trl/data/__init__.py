"""Offline datasets: on-disk storage, episode rows and replay buffers of episode windows."""

from anysafe_trl.data.episodes import episode_rows
from anysafe_trl.data.offline import (
    DatasetError,
    OfflineDataset,
    window_replay_buffer,
    write_offline_dataset,
)

__all__ = [
    "DatasetError",
    "OfflineDataset",
    "episode_rows",
    "window_replay_buffer",
    "write_offline_dataset",
]
