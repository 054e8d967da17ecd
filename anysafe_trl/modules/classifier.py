"""A failure classifier on the latent: the single-constraint margin of the Latent-Fix baseline."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP
from tqdm.auto import tqdm

__all__ = ["FailureClassifier", "train_failure_classifier"]


class FailureClassifier(nn.Module):
    """``l(z) = tanh(f(z))``: negative on latents of failures, positive elsewhere.

    A fixed-constraint filter (LatentSafe's, the paper's Latent-Fix) learns one failure set
    from labelled latents instead of a similarity to a constraint. Called with a constraint
    latent too (``margin(latent, constraint)``), it ignores it, so it plugs into
    :class:`~anysafe_trl.transforms.ConstraintRelabel` like any margin.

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
    *,
    steps: int = 2000,
    batch_size: int = 512,
    lr: float = 1e-3,
    hidden: Sequence[int] = (256, 256),
    seed: int = 0,
    progress: bool = True,
) -> FailureClassifier:
    """Fit a :class:`FailureClassifier` to labelled latents by balanced logistic regression.

    Args:
        rows: ``"latent"`` and a boolean ``"failure"`` entry.
        steps: Adam steps.
        batch_size: rows per step.
        lr: learning rate.
        hidden: widths of the hidden layers.
        seed: seed of initialisation and sampling.
        progress: show a tqdm bar.

    Returns:
        The trained classifier, in eval mode.

    Raises:
        ValueError: a class is missing from the labels.
    """
    latents, failure = rows["latent"], rows["failure"].reshape(-1)
    if failure.all() or not failure.any():
        raise ValueError(
            "train_failure_classifier: the labels need both failures and non-failures."
        )
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    classifier = FailureClassifier(latents.shape[-1], hidden)
    optimizer = torch.optim.Adam(classifier.parameters(), lr=lr)
    targets = (~failure).float().unsqueeze(-1)
    # Failures are rare: weight the classes equally.
    weight_failure = 0.5 / failure.float().mean()
    weight_safe = 0.5 / (1 - failure.float().mean())
    weights = torch.where(failure, weight_failure, weight_safe).unsqueeze(-1)
    for _ in tqdm(range(steps), desc="failure classifier", disable=not progress):
        index = torch.randint(len(latents), (batch_size,), generator=generator)
        loss = F.binary_cross_entropy_with_logits(
            classifier.logits(latents[index]), targets[index], weight=weights[index]
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return classifier.eval()
