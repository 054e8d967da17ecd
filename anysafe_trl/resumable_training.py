"""One resumable training loop: seeding, resume, random state, checkpoints, progress, logging."""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from anysafe_trl.checkpoints import (
    CheckpointError,
    load_checkpoint,
    load_state_strict,
    save_checkpoint,
)

__all__ = [
    "ResumableTraining",
    "callable_fingerprint",
    "load_finished_checkpoint",
    "random_state",
    "set_random_state",
    "state_fingerprint",
    "tensor_fingerprint",
]


def load_finished_checkpoint(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read the checkpoint of a finished [`ResumableTraining`][] run.

    Args:
        path: the checkpoint file.
        kind: the kind it must hold.

    Raises:
        CheckpointError: the file is missing, unreadable, of another kind, written by an older
            version, or of a run that has not finished.
    """
    checkpoint = load_checkpoint(path, kind)
    if "state" not in checkpoint or "complete" not in checkpoint:
        raise CheckpointError(
            f"Checkpoint {path} was written by an older version of anysafe_trl; retrain it."
        )
    if not checkpoint["complete"]:
        raise CheckpointError(
            f"{path} is a partial run (step {checkpoint['step']}); finish training first."
        )
    return checkpoint


def random_state() -> dict[str, Any]:
    """The global random state of torch: the CPU generator and every CUDA device's."""
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else []
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def set_random_state(state: Mapping[str, Any]) -> None:
    """Restore a [`random_state`][].

    Raises:
        CheckpointError: the state holds CUDA generators that this machine does not have.
    """
    torch.set_rng_state(state["cpu"])
    if state["cuda"]:
        if torch.cuda.device_count() < len(state["cuda"]):
            raise CheckpointError(
                f"The checkpoint holds the random state of {len(state['cuda'])} CUDA devices; "
                f"this machine has {torch.cuda.device_count()}."
            )
        torch.cuda.set_rng_state_all(state["cuda"])


def state_fingerprint(*modules: nn.Module | None) -> str:
    """A SHA-256 of the parameters and buffers of ``modules``, name by name.

    Two modules with the same fingerprint compute the same function (given the same code):
    use it to tie a checkpoint to the exact margin, constraint bank or world model it was
    trained with. ``None`` entries are skipped.

    Examples:
        >>> import torch
        >>> layer = torch.nn.Linear(2, 1)
        >>> state_fingerprint(layer) == state_fingerprint(layer)
        True
        >>> before = state_fingerprint(layer)
        >>> _ = layer.bias.data.add_(1e-6)
        >>> state_fingerprint(layer) == before
        False
    """
    digest = hashlib.sha256()
    for index, module in enumerate(modules):
        if module is not None:
            for name, tensor in module.state_dict().items():
                if isinstance(tensor, torch.Tensor):
                    _update(digest, f"{index}.{name}", tensor)
    return digest.hexdigest()


def tensor_fingerprint(*tensors: torch.Tensor | None) -> str:
    """A SHA-256 of the values, dtypes and shapes of ``tensors`` (``None`` entries skipped).

    Examples:
        >>> import torch
        >>> tensor_fingerprint(torch.zeros(3)) == tensor_fingerprint(torch.zeros(3, 1))
        False
    """
    digest = hashlib.sha256()
    for index, tensor in enumerate(tensors):
        if tensor is not None:
            _update(digest, str(index), tensor)
    return digest.hexdigest()


def callable_fingerprint(function: Any) -> str:
    """What a callable computes, as text that is the same in every process that defines it alike.

    ``repr`` of a `functools.partial` holds a memory address, so it differs between runs, and
    every lambda shares the name ``<lambda>``. Here a named function is its module and
    qualified name; a lambda or a nested function adds a digest of its code, defaults and
    closure; a partial is its function's fingerprint with its arguments; a module is its type
    with `state_fingerprint`; any other callable object is its type with its attributes.

    Examples:
        >>> import functools, math
        >>> callable_fingerprint(math.exp)
        'math.exp'
        >>> callable_fingerprint(functools.partial(math.pow, 2.0))
        'math.pow(2.0)'
        >>> callable_fingerprint(lambda x: x + 1) == callable_fingerprint(lambda x: x + 2)
        False
    """
    if isinstance(function, functools.partial):
        arguments = [_argument_text(value) for value in function.args]
        arguments += [f"{key}={_argument_text(value)}" for key, value in function.keywords.items()]
        return f"{callable_fingerprint(function.func)}({', '.join(arguments)})"
    if isinstance(function, nn.Module):
        return f"{_type_name(function)}[{state_fingerprint(function)}]"
    code = getattr(function, "__code__", None)
    name = f"{getattr(function, '__module__', None)}.{getattr(function, '__qualname__', '')}"
    if code is not None and ("<lambda>" in name or "<locals>" in name):
        digest = hashlib.sha256(code.co_code)
        digest.update(repr((code.co_consts, code.co_names, function.__defaults__)).encode())
        for cell in function.__closure__ or ():
            digest.update(_argument_text(cell.cell_contents).encode())
        return f"{name}[{digest.hexdigest()[:16]}]"
    if hasattr(function, "__qualname__"):
        return name
    attributes = ", ".join(f"{k}={_argument_text(v)}" for k, v in sorted(vars(function).items()))
    return f"{_type_name(function)}({attributes})"


def _type_name(value: Any) -> str:
    return f"{type(value).__module__}.{type(value).__qualname__}"


def _argument_text(value: Any) -> str:
    """An argument of a fingerprinted callable as text without memory addresses."""
    if isinstance(value, torch.Tensor):
        return f"tensor[{tensor_fingerprint(value)}]"
    if callable(value):
        return callable_fingerprint(value)
    if isinstance(value, list | tuple):
        return f"{type(value).__name__}({', '.join(_argument_text(v) for v in value)})"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k!r}: {_argument_text(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _update(digest: Any, name: str, tensor: torch.Tensor) -> None:
    tensor = tensor.detach().cpu().contiguous()
    digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
    digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())


class ResumableTraining:
    """The bookkeeping every trainer of this library shares, around the trainer's own update.

    On construction it seeds torch (CPU and CUDA). [`resume`][] reloads an existing
    checkpoint into the trainer's objects (modules, optimisers, anything with
    ``state_dict``/``load_state_dict``, and `torch.Generator` s) and the global random
    state, after checking that it continues *this* run: same kind, same ``fingerprint``
    (everything that defines the weights the run produces), not past ``total_steps``. Each
    [`advance`][] counts one update, moves the progress bar and, every ``checkpoint_every``
    updates and after the last, writes the checkpoint atomically. [`log`][] sends values
    to any torchrl `Logger` every ``log_every`` updates.

    A checkpoint holds ``"state"`` (the objects' state dicts), ``"random_state"``, ``"step"``,
    ``"complete"`` and ``"fingerprint"``, plus the trainer's ``static`` entries (what a loader
    needs to rebuild the objects) and the values given to [`advance`][]. Because seeding comes
    first, what is only known once the seeded objects exist (a network's structure) may be added
    to the ``fingerprint``, ``fingerprint_defaults`` and ``static`` attributes up to
    [`resume`][].

    Args:
        output: checkpoint file (``None``: no checkpoints, no resume).
        kind: the checkpoint kind, checked on load.
        total_steps: updates of the whole run.
        seed: seed of torch's generators.
        fingerprint: what defines the run; a nested dict of plain values.
        fingerprint_defaults: values of settings added since older checkpoints were written
            (same nesting): a checkpoint that lacks one counts as having its default.
        static: constant entries stored in every checkpoint.
        checkpoint_every: updates between checkpoints.
        log_every: updates between logged values.
        logger: any torchrl logger, or ``None``.
        description: label of the progress bar.
        progress: show a tqdm bar.

    Examples:
        >>> import tempfile, torch
        >>> path = tempfile.mkdtemp() + "/fit.pt"
        >>> def fit(steps, stop_at=None):
        ...     run = ResumableTraining(path, "demo", total_steps=steps, seed=0,
        ...                             fingerprint={"lr": 0.1}, checkpoint_every=2,
        ...                             progress=False)
        ...     weight = torch.nn.Parameter(torch.zeros(1))
        ...     optimizer = torch.optim.SGD([weight], lr=0.1)
        ...     run.resume(weight=torch.nn.ParameterList([weight]), optimizer=optimizer)
        ...     while not run.complete:
        ...         if run.step == stop_at:
        ...             raise KeyboardInterrupt
        ...         loss = (weight - torch.randn(1)).pow(2).sum()
        ...         optimizer.zero_grad(); loss.backward(); optimizer.step()
        ...         run.advance()
        ...     return weight.item()
        >>> full = fit(6)
        >>> import os; os.remove(path)
        >>> try:
        ...     fit(6, stop_at=3)
        ... except KeyboardInterrupt:
        ...     pass
        >>> fit(6) == full  # resumed from the checkpoint at step 2, to the same weights
        True
    """

    def __init__(
        self,
        output: str | os.PathLike | None,
        kind: str,
        *,
        total_steps: int,
        seed: int,
        fingerprint: Mapping[str, Any],
        fingerprint_defaults: Mapping[str, Any] | None = None,
        static: Mapping[str, Any] | None = None,
        checkpoint_every: int = 1000,
        log_every: int = 100,
        logger: Logger | None = None,
        description: str = "training",
        progress: bool = True,
    ) -> None:
        if total_steps < 1 or checkpoint_every < 1 or log_every < 1:
            raise ValueError(
                "ResumableTraining: total_steps, checkpoint_every and log_every must be >= 1, "
                f"got {total_steps}, {checkpoint_every}, {log_every}."
            )
        if logger is not None and not isinstance(logger, Logger):
            raise TypeError(
                f"ResumableTraining: logger must be a torchrl Logger, got {type(logger).__name__}."
            )
        torch.manual_seed(seed)
        self.output = None if output is None else Path(output)
        self.kind = kind
        self.total_steps = total_steps
        self.fingerprint = dict(fingerprint)
        self.fingerprint_defaults = dict(fingerprint_defaults or {})
        self.static = dict(static or {})
        self.checkpoint_every = checkpoint_every
        self.log_every = log_every
        self.logger = logger
        self.description = description
        self.progress = progress
        self.step = 0
        self._objects: dict[str, Any] = {}
        self._bar: tqdm | None = None

    @property
    def complete(self) -> bool:
        """Whether all ``total_steps`` updates are done."""
        return self.step >= self.total_steps

    @property
    def log_due(self) -> bool:
        """Whether the update just counted is one to log (every ``log_every``, and the last)."""
        return self.step % self.log_every == 0 or self.step == self.total_steps

    def resume(self, **objects: Any) -> dict[str, Any]:
        """Register what a checkpoint saves, and reload it from ``output`` if there is one.

        Args:
            **objects: by name, the objects whose state the checkpoint holds.

        Returns:
            The loaded checkpoint (empty for a fresh run). For a complete run only the
            objects that are modules are reloaded, and the random state is left alone.

        Raises:
            CheckpointError: the file is unreadable, of another kind or format, made by
                another run (the differing settings are named), past ``total_steps``, or its
                states do not fit the objects.
        """
        self._objects = objects
        if self.output is None or not self.output.exists():
            return {}
        checkpoint = load_checkpoint(self.output, self.kind)
        if "random_state" not in checkpoint or "fingerprint" not in checkpoint:
            raise CheckpointError(
                f"Checkpoint {self.output} was written by an older version of anysafe_trl; "
                "delete it to retrain."
            )
        saved = _with_defaults(checkpoint["fingerprint"], self.fingerprint_defaults)
        if saved != self.fingerprint:
            raise CheckpointError(
                f"Checkpoint {self.output} was made by another run (differs in "
                f"{_differences(saved, self.fingerprint)}); delete it or write to another file."
            )
        if checkpoint["step"] > self.total_steps:
            raise CheckpointError(
                f"Checkpoint {self.output} is at step {checkpoint['step']}, past the "
                f"{self.total_steps} steps asked for."
            )
        finished = checkpoint["step"] == self.total_steps
        for name, target in objects.items():
            if finished and not isinstance(target, nn.Module):
                continue
            state = checkpoint["state"][name]
            if isinstance(target, nn.Module):
                load_state_strict(target, state, self.output)
            elif isinstance(target, torch.Generator):
                target.set_state(state)
            else:
                target.load_state_dict(state)
        if not finished:
            set_random_state(checkpoint["random_state"])
        self.step = checkpoint["step"]
        return checkpoint

    def advance(self, **values: Any) -> int:
        """Count one finished update; write a checkpoint when one is due.

        Args:
            **values: plain values stored with the checkpoint (for example a frame counter).

        Returns:
            The number of updates done.
        """
        self.step += 1
        if self._bar is None:
            self._bar = tqdm(
                total=self.total_steps,
                initial=self.step - 1,
                desc=self.description,
                disable=not self.progress,
            )
        self._bar.update()
        if self.output is not None and (
            self.step % self.checkpoint_every == 0 or self.step == self.total_steps
        ):
            self.save(**values)
        if self.complete:
            self.close()
        return self.step

    def save(self, **values: Any) -> None:
        """Write the checkpoint of the current step atomically."""
        if self.output is None:
            raise ValueError("ResumableTraining.save: this run has no output file.")
        state = {
            name: target.get_state() if isinstance(target, torch.Generator) else target.state_dict()
            for name, target in self._objects.items()
        }
        save_checkpoint(
            self.output,
            self.kind,
            {
                **self.static,
                **values,
                "state": state,
                "random_state": random_state(),
                "step": self.step,
                "complete": self.complete,
                "fingerprint": self.fingerprint,
            },
        )

    def log(self, values: Mapping[str, float], **postfix: str) -> None:
        """Send ``values`` to the logger at the current step and show ``postfix`` on the bar.

        Call it after [`advance`][], when [`log_due`][].
        """
        if self.logger is not None:
            self.logger.log_metrics(dict(values), step=self.step)
        if self._bar is not None and postfix:
            self._bar.set_postfix(**postfix)

    def close(self) -> None:
        """Close the progress bar and flush the logger."""
        if self._bar is not None:
            self._bar.close()
        if self.logger is not None:
            self.logger.flush()

    def __enter__(self) -> ResumableTraining:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def _with_defaults(saved: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(saved)
    for key, default in defaults.items():
        if key not in merged:
            merged[key] = default
        elif isinstance(default, Mapping) and isinstance(merged[key], Mapping):
            merged[key] = _with_defaults(merged[key], default)
    return merged


def _differences(saved: Mapping[str, Any], wanted: Mapping[str, Any], prefix: str = "") -> list:
    names = []
    for key in sorted({*saved, *wanted}, key=str):
        old, new = saved.get(key), wanted.get(key)
        if isinstance(old, Mapping) and isinstance(new, Mapping):
            names += _differences(old, new, f"{prefix}{key}.")
        elif old != new:
            names.append(f"{prefix}{key}")
    return names
