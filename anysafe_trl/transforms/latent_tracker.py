"""Closed-loop latent tracking: the world model's posterior, updated from each real observation."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from anysafe_trl.world_models import RSSMWorldModel

__all__ = ["LatentTracker"]


class LatentTracker(Transform):
    """Write the world model's posterior latent of a real env's observations.

    At reset, each starting episode's latent is the single-observation latent
    ([`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single]); at every step the
    posterior is filtered from the previous latent, the action the env executed and the new
    observation, exactly as [`observe`][anysafe_trl.world_models.RSSMWorldModel.observe] filters an
    episode. The latent is never propagated open loop, so a filter on it reacts to what the
    camera sees.

    Args:
        world_model: the world model; used without gradients, left unchanged.
        latent_key: key the latent feature ``z`` is written to.
        state_key: key of the tracked stochastic state (carried from step to step).
        belief_key: key of the tracked deterministic state.
        action_key: key of the executed action.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from anysafe_trl.tasks.dubins import DubinsCarEnv
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> env = TransformedEnv(DubinsCarEnv(num_envs=2, seed=0), LatentTracker(model))
        >>> env.rollout(3)["next", "latent"].shape
        torch.Size([2, 3, 12])
    """

    def __init__(
        self,
        world_model: RSSMWorldModel,
        *,
        latent_key: str = "latent",
        state_key: str = "rssm_state",
        belief_key: str = "rssm_belief",
        action_key: str = "action",
    ) -> None:
        observation_keys = ["pixels", "proprio"] if world_model.config.proprio_dim else ["pixels"]
        super().__init__(in_keys=observation_keys, out_keys=[latent_key, state_key, belief_key])
        self.world_model = world_model.eval().requires_grad_(False)
        self.latent_key, self.state_key, self.belief_key = latent_key, state_key, belief_key
        self.action_key = action_key

    def _write(self, tensordict: TensorDictBase, latents: TensorDictBase) -> None:
        tensordict.set(self.latent_key, latents["latent"])
        tensordict.set(self.state_key, latents["state"])
        tensordict.set(self.belief_key, latents["belief"])

    def _observations(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select(*self.in_keys).to(next(self.world_model.parameters()).device)

    @torch.no_grad()
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        latents = self.world_model.encode_single(self._observations(tensordict_reset))
        latents = latents.to(tensordict_reset.device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and self.state_key in tensordict.keys():
            previous = TensorDict(
                state=tensordict[self.state_key],
                belief=tensordict[self.belief_key],
                latent=tensordict[self.latent_key],
                batch_size=tensordict.batch_size,
            )
            keep = mask.reshape(*tensordict.batch_size, 1)
            latents = latents.apply(lambda new, old: torch.where(keep, new, old), previous)
        self._write(tensordict_reset, latents)
        return tensordict_reset

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        previous = TensorDict(
            state=tensordict[self.state_key],
            belief=tensordict[self.belief_key],
            batch_size=tensordict.batch_size,
        )
        window = self._observations(next_tensordict).unsqueeze(-1)
        window["prev_action"] = tensordict[self.action_key].unsqueeze(-2).to(window.device)
        start = previous.to(window.device)
        latents = self.world_model.observe(window, start, sample=False).squeeze(-1)
        self._write(next_tensordict, latents.to(next_tensordict.device))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the latent, the stochastic state and the deterministic state."""
        shape, device = observation_spec.shape, observation_spec.device
        config = self.world_model.config
        for key, size in (
            (self.latent_key, config.latent_dim),
            (self.state_key, config.stoch_dim),
            (self.belief_key, config.deter_dim),
        ):
            observation_spec[key] = Unbounded((*shape, size), device=device)
        return observation_spec
