"""A torchrl `Logger` that writes rerun ``.rrd`` recordings."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import torch
from torchrl.record.loggers import Logger

__all__ = ["RerunLogger"]


class RerunLogger(Logger):
    """Log scalars, images and videos against a step counter into one ``.rrd`` file.

    A torchrl logger like `CSVLogger`: every trainer of this
    library takes any torchrl logger as ``logger=``, and this one writes a rerun recording
    that needs no viewer while it is written (open it later with ``rerun <file>.rrd``). The
    file is ``<log_dir>/<exp_name>.rrd``. An existing recording is kept unless ``overwrite``:
    the new one is then numbered (``<exp_name>.1.rrd``, ``<exp_name>.2.rrd``, ...), so a
    resumed run does not erase the part recorded before the interruption. The file is written
    from the first thing logged: a logger that logs nothing (a finished training that is only
    reloaded) leaves no file.

    Args:
        exp_name: name of the recording file, without the suffix.
        log_dir: folder of the recording.
        application_id: the application name shown by the rerun viewer.
        overwrite: replace an existing recording instead of numbering the new one.

    Examples:
        >>> import tempfile, torch
        >>> logger = RerunLogger("run", tempfile.mkdtemp())
        >>> logger.log_scalar("loss/total", 1.5, step=0)
        >>> logger.log_image("frames", torch.zeros(2, 3, 8, 8, dtype=torch.uint8), step=0)
        >>> logger.shutdown()
        >>> logger.path.name, logger.path.stat().st_size > 0
        ('run.rrd', True)
        >>> unused = RerunLogger("run", logger.log_dir)
        >>> unused.path.name  # the first recording is kept
        'run.1.rrd'
        >>> unused.shutdown(); unused.path.exists()  # nothing logged: no file
        False
    """

    def __init__(
        self,
        exp_name: str,
        log_dir: str | os.PathLike,
        *,
        application_id: str = "anysafe_trl",
        overwrite: bool = False,
    ) -> None:
        self.application_id = application_id
        self.path = _recording_path(Path(log_dir), exp_name, overwrite)
        super().__init__(exp_name=exp_name, log_dir=str(log_dir))

    def _create_experiment(self) -> None:
        return None  # the recording starts with the first thing logged

    @property
    def experiment(self) -> rr.RecordingStream:
        """The rerun stream, created (with its file) by the first thing logged."""
        if self._stream is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = rr.RecordingStream(self.application_id)
            self._stream.save(str(self.path))
        return self._stream

    @experiment.setter
    def experiment(self, stream: rr.RecordingStream | None) -> None:
        self._stream = stream

    def shutdown(self, timeout: float | None = None) -> None:
        """Flush and close the recording; one that never started stays unwritten."""
        if self._stream is not None:
            super().shutdown(timeout)

    def _at(self, step: int | None) -> None:
        if step is not None:
            self.experiment.set_time("step", sequence=int(step))

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        """Log one value under the entity path ``name`` (for example ``"loss/kl"``)."""
        self._at(step)
        self.experiment.log(name, rr.Scalars(float(value)))

    def log_image(self, name: str, images: torch.Tensor, step: int | None = None) -> None:
        """Log ``uint8`` images ``[N, C, H, W]`` side by side under ``name``.

        Raises:
            ValueError: the images are not ``uint8 [N, C, H, W]``.
        """
        if images.dtype != torch.uint8 or images.ndim != 4:
            raise ValueError(
                "RerunLogger.log_image: expected uint8 [N, C, H, W], "
                f"got {images.dtype} {tuple(images.shape)}."
            )
        row = torch.cat(list(images.detach().cpu()), -1)  # [C, H, N * W]
        self._at(step)
        self.experiment.log(name, rr.Image(np.ascontiguousarray(row.permute(1, 2, 0).numpy())))

    def log_video(
        self, name: str, video: torch.Tensor, step: int | None = None, **kwargs: Any
    ) -> None:
        """Log ``uint8`` frames ``[T, C, H, W]`` (or ``[N, T, C, H, W]``) as images.

        Frame ``t`` goes to step ``step + t``; ``N`` videos show side by side. Other keyword
        arguments are ignored.
        """
        if video.ndim == 4:
            video = video.unsqueeze(0)
        if video.ndim != 5:
            raise ValueError(
                f"RerunLogger.log_video: expected [T, C, H, W] or [N, T, C, H, W] frames, got "
                f"{tuple(video.shape)}."
            )
        start = 0 if step is None else int(step)
        for offset in range(video.shape[1]):
            self.log_image(name, video[:, offset], step=start + offset)

    def log_hparams(self, cfg: dict) -> None:
        """Log a configuration as a JSON text document under ``"hparams"``."""
        self.experiment.log(
            "hparams", rr.TextDocument(json.dumps(dict(cfg), indent=2, default=str)), static=True
        )

    def log_histogram(self, name: str, data: Sequence, **kwargs: Any) -> None:
        """Log the counts of ``data`` in ``bins`` (default 10) bins as a bar chart."""
        values = torch.as_tensor(data, dtype=torch.float32).flatten()
        counts = torch.histc(values, bins=int(kwargs.get("bins", 10)))
        self._at(kwargs.get("step"))
        self.experiment.log(name, rr.BarChart(counts.numpy()))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(path={str(self.path)!r})"


def _recording_path(log_dir: Path, exp_name: str, overwrite: bool) -> Path:
    path = log_dir / f"{exp_name}.rrd"
    number = 0
    while path.exists() and not overwrite:
        number += 1
        path = log_dir / f"{exp_name}.{number}.rrd"
    return path
