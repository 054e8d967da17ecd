"""Rerun recordings of training runs, written to ``.rrd`` files with no viewer needed."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import rerun as rr
import torch

__all__ = ["RerunRecorder"]


class RerunRecorder:
    """Log scalars and images against a step counter into one ``.rrd`` file.

    Open the file with ``rerun path/to/file.rrd``.

    Args:
        path: the ``.rrd`` file to write.
        application_id: the application name shown by the rerun viewer.

    Examples:
        >>> import tempfile, torch
        >>> recorder = RerunRecorder(tempfile.mkdtemp() + "/run.rrd")
        >>> recorder.scalars(0, {"loss/total": 1.5})
        >>> recorder.images(0, "frames", torch.zeros(2, 3, 8, 8, dtype=torch.uint8))
        >>> recorder.close()
    """

    def __init__(self, path: str | os.PathLike, application_id: str = "anysafe_trl") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = rr.RecordingStream(application_id)
        self._stream.save(str(self.path))

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Log one value per entity path (for example ``"loss/kl"``) at ``step``."""
        self._stream.set_time("step", sequence=step)
        for name, value in values.items():
            self._stream.log(name, rr.Scalars(float(value)))

    def images(self, step: int, name: str, images: torch.Tensor) -> None:
        """Log ``uint8`` images ``[N, C, H, W]`` side by side under ``name`` at ``step``."""
        if images.dtype != torch.uint8 or images.ndim != 4:
            raise ValueError(
                "RerunRecorder.images: expected uint8 [N, C, H, W], "
                f"got {images.dtype} {tuple(images.shape)}."
            )
        row = torch.cat(list(images.detach().cpu()), -1)  # [C, H, N * W]
        self._stream.set_time("step", sequence=step)
        self._stream.log(name, rr.Image(np.ascontiguousarray(row.permute(1, 2, 0).numpy())))

    def close(self) -> None:
        """Flush everything to the file."""
        self._stream.flush()
