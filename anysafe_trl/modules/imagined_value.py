"""The safety value of an action, read from the world model's imagination of the fallback."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

if TYPE_CHECKING:
    from anysafe_trl.world_models import RSSMWorldModel

__all__ = ["ImaginedFallbackValue"]


class ImaginedFallbackValue(TensorDictModuleBase):
    """Value of an action as the lowest margin of an imagined rollout: take it, then fall back.

    ``Q_H(z, a; c) = min(l(z), l(z_1), ..., l(z_H))`` with ``z_1 = f(z, a)`` and
    ``z_{k+1} = f(z_k, pi_safe(z_k; c))``, stepped with the world model's prior mean
    ([`imagine`][anysafe_trl.world_models.RSSMWorldModel.imagine] with ``sample=False``): the
    value of taking ``a`` now and the fallback policy for ``H - 1`` steps after, over those
    ``H`` steps, with no discount and no critic. It writes ``"state_action_value"`` from the
    same inputs as a critic plus the RSSM state that
    [`LatentTracker`][anysafe_trl.transforms.LatentTracker] writes, so a
    [`LeastRestrictiveFilter`][] can use it in the critic's place. The check then rests on the
    world model and the margin, which the calibration covers, instead of on how well the critic
    learned the value.

    Args:
        world_model: the world model whose prior is imagined.
        actor: the fallback policy ``pi_safe(z; c)``, writing ``action_key``.
        margin: a TensorDict module writing ``margin_key`` from ``latent_key`` and the constraint
            (for example [`similarity_margin`][anysafe_trl.modules.similarity_margin]).
        horizon: imagined steps ``H >= 1``.
        latent_key: key of the latent the actor and the margin read.
        state_key: key of the RSSM stochastic state.
        belief_key: key of the RSSM deterministic belief.
        action_key: key of the action to evaluate (and of the actor's output).
        margin_key: key the margin module writes.
        value_key: key the value is written to.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16,
        ...                                   channels=4, action_dim=1))
        >>> brake = TensorDictModule(lambda z: torch.zeros(*z.shape[:-1], 1), ["latent"],
        ...                          ["action"])
        >>> margin = TensorDictModule(lambda z, c: -(z * c).sum(-1, keepdim=True),
        ...                           ["latent", "constraint"], ["margin"])
        >>> value = ImaginedFallbackValue(model, brake, margin, horizon=3)
        >>> start = model.initial_state([2])
        >>> td = TensorDict(latent=torch.zeros(2, 12), rssm_state=start["state"],
        ...                 rssm_belief=start["belief"], action=torch.ones(2, 1),
        ...                 constraint=torch.randn(2, 12), batch_size=[2])
        >>> value(td)["state_action_value"].shape
        torch.Size([2, 1])
        >>> bool((value(td)["state_action_value"] <= margin(td)["margin"]).all())
        True
    """

    def __init__(
        self,
        world_model: RSSMWorldModel,
        actor: TensorDictModuleBase,
        margin: TensorDictModuleBase,
        *,
        horizon: int,
        latent_key: str = "latent",
        state_key: str = "rssm_state",
        belief_key: str = "rssm_belief",
        action_key: str = "action",
        margin_key: str = "margin",
        value_key: str = "state_action_value",
    ) -> None:
        super().__init__()
        if int(horizon) < 1:
            raise ValueError(f"ImaginedFallbackValue: horizon must be >= 1, got {horizon}.")
        self.world_model = world_model
        self.actor = actor
        self.margin = margin
        self.horizon = int(horizon)
        self.latent_key = latent_key
        self.state_key = state_key
        self.belief_key = belief_key
        self.action_key = action_key
        self.margin_key = margin_key
        self.value_key = value_key
        self.in_keys = sorted(
            {*actor.in_keys, *margin.in_keys, latent_key, state_key, belief_key, action_key},
            key=str,
        )
        self.out_keys = [value_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the lowest imagined margin of taking the action, then the fallback."""
        missing = [key for key in self.in_keys if tensordict.get(key, None) is None]
        if missing:
            raise KeyError(
                f"ImaginedFallbackValue: the input lacks {missing} (a LatentTracker on the "
                "env writes the RSSM state)."
            )
        imagined = tensordict.select(*self.in_keys).clone(False)
        state, belief = tensordict.get(self.state_key), tensordict.get(self.belief_key)
        action = tensordict.get(self.action_key)
        latents = [tensordict.get(self.latent_key)]
        for step in range(self.horizon):
            prior = self.world_model.imagine(
                TensorDict(
                    state=state, belief=belief, action=action, batch_size=tensordict.batch_size
                ),
                sample=False,
            )
            state, belief = prior["state"], prior["belief"]
            latents.append(prior["latent"])
            if step + 1 < self.horizon:
                imagined.set(self.latent_key, prior["latent"])
                action = self.actor(imagined).get(self.action_key)
        # One margin call for the whole imagined path: [H + 1, *batch].
        path = imagined.unsqueeze(0).expand(len(latents), *imagined.batch_size).clone(False)
        path.set(self.latent_key, torch.stack(latents))
        margins = self.margin(path).get(self.margin_key)
        return tensordict.set(self.value_key, margins.amin(0))
