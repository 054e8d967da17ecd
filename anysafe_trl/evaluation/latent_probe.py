"""How much of the true state a world model's latents hold: a regression probe."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import MLP

from anysafe_trl.data import OfflineDataset, window_replay_buffer
from anysafe_trl.world_models import RSSMWorldModel

__all__ = ["LatentProbeReport", "probe_world_model"]


@dataclass(frozen=True)
class LatentProbeReport:
    """Probe quality on one kind of latent.

    Args:
        r2: coefficient of determination averaged over the targets.
        position_rmse: root mean squared error of the first two targets (the position).
        count: number of latents evaluated.

    Examples:
        >>> LatentProbeReport(r2=0.99, position_rmse=0.04, count=4096).position_rmse
        0.04
    """

    r2: float
    position_rmse: float
    count: int


@torch.no_grad()
def _windows(
    model: RSSMWorldModel, data: TensorDictBase, observed: int, imagined: int, count: int, seed: int
):
    """Posterior latents of ``observed`` rows, then ``imagined`` prior steps on true actions."""
    generator = torch.Generator().manual_seed(seed)
    length = observed + imagined
    windows = window_replay_buffer(
        data, batch_size=count, slice_len=length, generator=generator
    ).sample()
    windows = windows.to(next(model.parameters()).device)
    posterior = model.observe(windows[:, :observed], sample=False)
    current = posterior[:, -1]
    priors = []
    for k in range(imagined):
        current = current.set("action", windows["prev_action"][:, observed + k])
        current = model.imagine(current, sample=False)
        priors.append(current["latent"])
    return windows, posterior["latent"], torch.stack(priors, 1) if priors else None


def probe_world_model(
    model: RSSMWorldModel,
    dataset: OfflineDataset,
    *,
    train_split: str = "train",
    test_split: str = "test",
    targets: Callable[[torch.Tensor], torch.Tensor],
    target_key: str = "state",
    prior_steps: Sequence[int] = (1, 5, 16),
    observed: int = 16,
    windows: int = 1024,
    probe_steps: int = 5000,
    seed: int = 0,
) -> dict[str, LatentProbeReport]:
    """Train an MLP probe from posterior latents to state targets and score it on held-out data.

    The probe is fit on posterior latents of ``train_split`` windows; the same probe is then
    scored on the ``test_split``: on posterior latents, on prior latents after each of
    ``prior_steps`` imagined steps (from the posterior at the end of an observed window, with
    the true actions), and on
    [`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single] latents of single
    images. Single images are also scored by a probe of their own, fit on single-image latents of
    the same training rows (``"single_own_probe"``): the first score says whether single-image
    latents live where posteriors do, the second what they encode. Positions (the first two targets)
    are in the state's units.

    Args:
        model: the world model.
        dataset: the offline dataset (its rows need ``target_key``).
        train_split: split the probe is fit on.
        test_split: split the probe is scored on.
        targets: maps ``target_key`` to probe targets whose first two entries are the position.
        target_key: the dataset entry the targets are computed from.
        prior_steps: imagination horizons to score.
        observed: rows observed before imagining.
        windows: windows sampled per split.
        probe_steps: Adam steps of the probe.
        seed: seed of window sampling and of the probe.

    Returns:
        Reports under ``"posterior"``, ``"prior_<k>"``, ``"single"`` and
        ``"single_own_probe"``.
    """
    if any(k < 1 for k in prior_steps):
        raise ValueError(
            f"probe_world_model: prior_steps must all be >= 1, got {list(prior_steps)}."
        )
    horizon = max(prior_steps, default=0)
    model.eval()
    train_windows, train_latents, _ = _windows(
        model, dataset[train_split], observed, 0, windows, seed
    )
    inputs = train_latents.flatten(0, 1)
    outputs = targets(train_windows[target_key][:, :observed]).flatten(0, 1)
    probe = _fit_probe(inputs, outputs, probe_steps, seed)

    test_windows, test_latents, priors = _windows(
        model, dataset[test_split], observed, horizon, windows, seed + 1
    )
    test_targets = targets(test_windows[target_key])
    reports = {
        "posterior": _score(
            probe, test_latents.flatten(0, 1), test_targets[:, :observed].flatten(0, 1)
        )
    }
    for k in prior_steps:
        reports[f"prior_{k}"] = _score(probe, priors[:, k - 1], test_targets[:, observed + k - 1])
    keys = ["pixels", "proprio"] if model.config.proprio_dim else ["pixels"]
    with torch.no_grad():
        single = model.encode_single(test_windows[:, 0].select(*keys))["latent"]
        train_single = model.encode_single(train_windows[:, :observed].select(*keys).flatten(0, 1))[
            "latent"
        ]
    reports["single"] = _score(probe, single, test_targets[:, 0])
    own_probe = _fit_probe(train_single, outputs, probe_steps, seed)
    reports["single_own_probe"] = _score(own_probe, single, test_targets[:, 0])
    return reports


def _fit_probe(inputs: torch.Tensor, outputs: torch.Tensor, steps: int, seed: int) -> nn.Module:
    # The probe's own stream: seeded here, and the caller's global state restored after, so
    # neither what ran before nor what runs after can move a probe's number.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mean, std = inputs.mean(0), inputs.std(0).clamp(min=1e-6)
        network = MLP(inputs.shape[-1], outputs.shape[-1], depth=2, num_cells=256)
        optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
        normalised = (inputs - mean) / std
        for _ in range(steps):
            index = torch.randint(len(inputs), (512,))
            loss = (network(normalised[index]) - outputs[index]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    network.eval()
    return nn.Sequential(_Standardise(mean, std), network)


class _Standardise(nn.Module):
    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


@torch.no_grad()
def _score(probe: nn.Module, latents: torch.Tensor, truth: torch.Tensor) -> LatentProbeReport:
    predicted = probe(latents)
    residual = (predicted - truth).pow(2).sum(0)
    spread = (truth - truth.mean(0)).pow(2).sum(0).clamp(min=1e-12)
    position_error = (predicted[:, :2] - truth[:, :2]).pow(2).sum(-1).mean().sqrt()
    return LatentProbeReport(
        r2=float((1 - residual / spread).mean()),
        position_rmse=float(position_error),
        count=len(latents),
    )
