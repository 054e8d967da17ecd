"""A failure classifier on the latent: the single-constraint margin of the Latent-Fix baseline."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP
from torchrl.record.loggers import Logger

from anysafe_trl._checks import require_entries
from anysafe_trl.checkpoints import load_state_strict
from anysafe_trl.resumable_training import (
    ResumableTraining,
    load_finished_checkpoint,
    tensor_fingerprint,
)

__all__ = ["FailureClassifier", "load_failure_classifier", "train_failure_classifier"]

CHECKPOINT_KIND = "failure_classifier"


class FailureClassifier(nn.Module):
    """``l(z) = tanh(f(z))``: negative on latents of failures, positive elsewhere.

    A fixed-constraint filter (LatentSafe's, the paper's Latent-Fix) learns one failure set
    from labelled latents instead of a similarity to a constraint. Called with a constraint
    latent too (``margin(latent, constraint)``), it ignores it, so it plugs into
    [`ConstraintRelabel`][anysafe_trl.transforms.ConstraintRelabel] like any margin.

    Args:
        latent_dim: size of the latent.
        hidden: widths of the hidden layers.

    Examples:
        >>> import torch
        >>> classifier = FailureClassifier(8, hidden=(16,))
        >>> margin = classifier(torch.randn(5, 8), torch.randn(5, 8))
        >>> margin.shape, bool(margin.abs().max() < 1)
        (torch.Size([5, 1]), True)
    """

    def __init__(self, latent_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.hidden = tuple(hidden)
        self.network = MLP(
            in_features=latent_dim,
            out_features=1,
            num_cells=list(hidden),
            activation_class=nn.SiLU,
        )

    def logits(self, latent: torch.Tensor) -> torch.Tensor:
        """Safe-versus-failure logits ``[..., 1]`` (positive: safe)."""
        return self.network(latent)

    def forward(self, latent: torch.Tensor, constraint: torch.Tensor | None = None) -> torch.Tensor:
        """Margins ``[..., 1]`` in ``(-1, 1)``; ``constraint`` is ignored."""
        return self.logits(latent).tanh()


def train_failure_classifier(
    rows: TensorDictBase,
    output: str | os.PathLike | None = None,
    *,
    steps: int = 2000,
    batch_size: int = 512,
    lr: float = 1e-3,
    hidden: Sequence[int] = (256, 256),
    seed: int = 0,
    checkpoint_every: int = 1000,
    logger: Logger | None = None,
    progress: bool = True,
) -> FailureClassifier:
    """Fit a [`FailureClassifier`][] to labelled latents by balanced logistic regression.

    With an ``output`` file the run is resumable
    ([`ResumableTraining`][anysafe_trl.resumable_training.ResumableTraining]) and reloads with
    [`load_failure_classifier`][].

    Args:
        rows: ``"latent"`` and a boolean ``"failure"`` entry.
        output: optional checkpoint file.
        steps: Adam steps.
        batch_size: rows per step.
        lr: learning rate.
        hidden: widths of the hidden layers.
        seed: seed of initialisation and sampling.
        checkpoint_every: steps between checkpoints.
        logger: any torchrl logger for the loss.
        progress: show a tqdm bar.

    Returns:
        The trained classifier, in eval mode.

    Raises:
        KeyError: the rows lack ``"latent"`` or ``"failure"``.
        ValueError: a class is missing from the labels.
    """
    require_entries(rows, ("latent", "failure"), "train_failure_classifier")
    latents, failure = rows["latent"], rows["failure"].reshape(-1)
    if failure.all() or not failure.any():
        raise ValueError(
            "train_failure_classifier: the labels need both failures and non-failures."
        )
    settings = {"batch_size": batch_size, "lr": lr, "hidden": tuple(hidden), "seed": seed}
    run = ResumableTraining(
        output,
        CHECKPOINT_KIND,
        total_steps=steps,
        seed=seed,
        fingerprint={**settings, "rows": tensor_fingerprint(latents, failure)},
        static={"latent_dim": latents.shape[-1], "hidden": tuple(hidden)},
        checkpoint_every=checkpoint_every,
        logger=logger,
        description="failure classifier",
        progress=progress,
    )
    generator = torch.Generator().manual_seed(seed)
    classifier = FailureClassifier(latents.shape[-1], hidden)
    optimizer = torch.optim.Adam(classifier.parameters(), lr=lr)
    run.resume(model=classifier, optimizer=optimizer, generator=generator)
    targets = (~failure).float().unsqueeze(-1)
    # Failures are rare: weight the classes equally.
    weight_failure = 0.5 / failure.float().mean()
    weight_safe = 0.5 / (1 - failure.float().mean())
    weights = torch.where(failure, weight_failure, weight_safe).unsqueeze(-1)
    with run:
        while not run.complete:
            index = torch.randint(len(latents), (batch_size,), generator=generator)
            loss = F.binary_cross_entropy_with_logits(
                classifier.logits(latents[index]), targets[index], weight=weights[index]
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            run.advance()
            if run.log_due:
                run.log({"classifier/loss": loss.item()}, loss=f"{loss.item():.4f}")
    return classifier.eval()


def load_failure_classifier(path: str | os.PathLike) -> FailureClassifier:
    """Load a classifier written by [`train_failure_classifier`][].

    Args:
        path: the checkpoint file.

    Raises:
        CheckpointError: the file is missing, truncated, of another kind, partial, or does
            not fit.
    """
    checkpoint = load_finished_checkpoint(path, CHECKPOINT_KIND)
    classifier = FailureClassifier(checkpoint["latent_dim"], checkpoint["hidden"])
    load_state_strict(classifier, checkpoint["state"]["model"], path)
    return classifier.eval()
