"""Offline datasets: on-disk storage and replay buffers of episode windows."""

from anysafe_trl.data.offline import (
    DatasetError,
    OfflineDataset,
    window_replay_buffer,
    write_offline_dataset,
)

__all__ = ["DatasetError", "OfflineDataset", "window_replay_buffer", "write_offline_dataset"]
