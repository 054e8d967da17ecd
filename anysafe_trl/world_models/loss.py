"""Training objective of the RSSM world model as a TorchRL loss module."""

from __future__ import annotations

import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch.distributions import Normal, kl_divergence
from torchrl.objectives import LossModule

from anysafe_trl.world_models.rssm import RSSMWorldModel

__all__ = ["RSSMWorldModelLoss"]


class RSSMWorldModelLoss(LossModule):
    """KL with free nats and balancing, plus image and proprioception reconstruction.

    ``loss_kl = kl_scale * mean(max(free_nats, balance * KL(sg(q) || p) + (1 - balance) *
    KL(q || sg(p))))`` over the window's rows, where ``q`` is the posterior and ``p`` the prior;
    the reconstructions are Gaussian log-likelihoods with unit variance (squared errors summed
    over pixels and over proprioception entries, averaged over rows).

    Args:
        world_model: the model to train.
        free_nats: KL below this many nats per row is not penalised.
        kl_balance: weight of the term that trains the prior toward the posterior.
        kl_scale: weight of the KL loss.
        proprio_scale: weight of the proprioception loss.
        foreground_weight: extra weight of pixels in proportion to how far they are from the
            batch's mean image (the background, when objects are small and move). Small objects
            otherwise give so little reconstruction error that the model first learns the
            background alone; ``0`` is the plain squared error.
        auxiliary_key: window entry the model's auxiliary head predicts (see
            `RSSMConfig.auxiliary_dim`), flattened per row; needed exactly when the model
            has that head.
        auxiliary_weight: weight of its squared error, in units of each entry's spread over
            the training data ([`RSSMWorldModel.set_auxiliary_statistics`][]).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.world_models import RSSMConfig
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> loss = RSSMWorldModelLoss(model)
        >>> window = TensorDict(
        ...     pixels=torch.randint(0, 256, (2, 5, 3, 64, 64), dtype=torch.uint8),
        ...     proprio=torch.rand(2, 5, 2), prev_action=torch.rand(2, 5, 1), batch_size=[2, 5])
        >>> sorted(loss(window).keys())
        ['kl', 'loss_kl', 'loss_pixels', 'loss_proprio']
    """

    def __init__(
        self,
        world_model: RSSMWorldModel,
        *,
        free_nats: float = 1.0,
        kl_balance: float = 0.8,
        kl_scale: float = 1.0,
        proprio_scale: float = 1.0,
        foreground_weight: float = 0.0,
        auxiliary_key: str | None = None,
        auxiliary_weight: float = 1.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= kl_balance <= 1.0:
            raise ValueError(f"RSSMWorldModelLoss: kl_balance must be in [0, 1], got {kl_balance}.")
        if free_nats < 0:
            raise ValueError(f"RSSMWorldModelLoss: free_nats must be >= 0, got {free_nats}.")
        self.world_model = world_model
        self.free_nats = free_nats
        self.kl_balance = kl_balance
        self.kl_scale = kl_scale
        self.proprio_scale = proprio_scale
        if foreground_weight < 0:
            raise ValueError(
                f"RSSMWorldModelLoss: foreground_weight must be >= 0, got {foreground_weight}."
            )
        self.foreground_weight = foreground_weight
        if bool(world_model.config.auxiliary_dim) != (auxiliary_key is not None):
            raise ValueError(
                "RSSMWorldModelLoss: auxiliary_key names the target of the model's auxiliary "
                f"head; got {auxiliary_key!r} for a model with auxiliary_dim "
                f"{world_model.config.auxiliary_dim}."
            )
        if auxiliary_weight < 0:
            raise ValueError(
                f"RSSMWorldModelLoss: auxiliary_weight must be >= 0, got {auxiliary_weight}."
            )
        self.auxiliary_key = auxiliary_key
        self.auxiliary_weight = auxiliary_weight

    def forward(self, window: TensorDictBase) -> TensorDict:
        """Losses of a ``[*batch, T]`` window (see [`RSSMWorldModel.observe`][] for its keys)."""
        model = self.world_model
        latents = model.observe(window)
        posterior = Normal(latents["post_mean"], latents["post_std"])
        prior = Normal(latents["prior_mean"], latents["prior_std"])
        posterior_fixed = Normal(latents["post_mean"].detach(), latents["post_std"].detach())
        prior_fixed = Normal(latents["prior_mean"].detach(), latents["prior_std"].detach())
        train_prior = kl_divergence(posterior_fixed, prior).sum(-1)
        train_posterior = kl_divergence(posterior, prior_fixed).sum(-1)
        balanced = self.kl_balance * train_prior + (1 - self.kl_balance) * train_posterior
        reconstruction = model.decode(latents)
        targets = model.image_targets(window["pixels"])
        rows = targets.shape[:-3].numel()
        if self.foreground_weight:
            background = targets.flatten(0, -4).mean(0)
            weight = 1 + self.foreground_weight * (targets - background).abs()
            pixel_error = (weight * (reconstruction["reco_pixels"] - targets).pow(2)).sum() / rows
        else:
            pixel_error = F.mse_loss(reconstruction["reco_pixels"], targets, reduction="sum") / rows
        losses = TensorDict(
            loss_kl=self.kl_scale * balanced.clamp(min=self.free_nats).mean(),
            loss_pixels=pixel_error,
            kl=train_prior.mean().detach(),
        )
        if "reco_proprio" in reconstruction.keys():
            proprio_error = (reconstruction["reco_proprio"] - window["proprio"]).pow(2).sum(-1)
            losses["loss_proprio"] = self.proprio_scale * proprio_error.mean()
        if self.auxiliary_key is not None:
            if self.auxiliary_key not in window.keys():
                raise KeyError(
                    f"RSSMWorldModelLoss: {self.auxiliary_key!r} is not in the window "
                    f"(keys: {sorted(window.keys())})."
                )
            target = window[self.auxiliary_key].flatten(len(window.batch_size))
            if target.shape[-1] != self.world_model.config.auxiliary_dim:
                raise ValueError(
                    f"RSSMWorldModelLoss: {self.auxiliary_key!r} has "
                    f"{target.shape[-1]} entries per row, the auxiliary head predicts "
                    f"{self.world_model.config.auxiliary_dim}."
                )
            error = (reconstruction["reco_auxiliary"] - target) / self.world_model.auxiliary_std
            losses["loss_auxiliary"] = self.auxiliary_weight * error.pow(2).sum(-1).mean()
        return losses
