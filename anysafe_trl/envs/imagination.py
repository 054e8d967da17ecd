"""A TorchRL environment that rolls out in a world model's latent space."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from anysafe_trl.world_models import RSSMImagination, RSSMWorldModel

__all__ = ["LatentImaginationEnv"]


class LatentImaginationEnv(ModelBasedEnvBase):
    """Many imagined rollouts of an RSSM world model, stepped as one batch.

    ``reset`` draws start latents (``"state"`` and ``"belief"``) from a bank, typically the
    posterior latents of a dataset
    ([`observe_episodes`][anysafe_trl.world_models.RSSMWorldModel.observe_episodes]), or takes the
    given ones with ``reset(td, set_state=True)``. ``step`` applies the prior dynamics. Episodes
    never end on their own: the imagination horizon is torchrl's `StepCounter`
    (``StepCounter(max_steps)`` truncates them), and what makes a state a failure is written by
    transforms (for example a margin), not by this env.

    Observations: ``"latent"`` (the feature downstream modules read), ``"state"`` and
    ``"belief"``. The action is bounded in ``[-1, 1]^action_dim``.

    Args:
        world_model: the world model; it is used without gradients and left unchanged.
        start_latents: bank of start latents with ``"state"`` and ``"belief"`` entries.
        num_envs: imagined rollouts in the batch.
        sample: sample stochastic states during imagination; ``False`` follows prior means.
        seed: seed of the start draws.

    Examples:
        >>> import torch
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> bank = model.initial_state(torch.Size([10]))
        >>> env = TransformedEnv(LatentImaginationEnv(model, bank, num_envs=6, seed=0),
        ...                      StepCounter(max_steps=16))
        >>> check_env_specs(env)
        >>> env.rollout(20)["next", "latent"].shape  # stops at the 16-step horizon
        torch.Size([6, 16, 12])
    """

    _supports_set_state = True

    def __init__(
        self,
        world_model: RSSMWorldModel,
        start_latents: TensorDictBase,
        *,
        num_envs: int = 256,
        sample: bool = True,
        seed: int | None = None,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(
                f"LatentImaginationEnv: num_envs must be an int >= 1, got {num_envs!r}."
            )
        config = world_model.config
        for key, size in (("state", config.stoch_dim), ("belief", config.deter_dim)):
            value = start_latents.get(key, None)
            if value is None or value.ndim != 2 or value.shape[-1] != size:
                found = None if value is None else tuple(value.shape)
                raise ValueError(
                    f"LatentImaginationEnv: start_latents needs {key!r} of shape [N, {size}], "
                    f"got {found}."
                )
        device = next(world_model.parameters()).device
        super().__init__(
            RSSMImagination(world_model, sample=sample),
            device=device,
            batch_size=torch.Size([num_envs]),
        )
        # Held as buffers: they are part of the env's state_dict (and of its fingerprint).
        self.start_latents = TensorDictParams(
            start_latents.select("state", "belief").to(device).to_tensordict(), no_convert=True
        )
        shape = self.batch_size
        latents = Composite(
            state=Unbounded((*shape, config.stoch_dim), device=device),
            belief=Unbounded((*shape, config.deter_dim), device=device),
            shape=shape,
            device=device,
        )
        self.observation_spec = latents.clone().set(
            "latent", Unbounded((*shape, config.latent_dim), device=device)
        )
        self.state_spec = latents
        self.action_spec = Bounded(-1.0, 1.0, (*shape, config.action_dim), device=device)
        self.reward_spec = Composite(shape=shape, device=device)
        flag = Categorical(2, (*shape, 1), dtype=torch.bool, device=device)
        self.full_done_spec = Composite(
            done=flag, terminated=flag.clone(), shape=shape, device=device
        )
        self._generator = torch.Generator(device=device)
        self.set_seed(
            seed if seed is not None else int(torch.empty((), dtype=torch.int64).random_())
        )

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) % (2**63))

    def _reset(
        self, tensordict: TensorDictBase | None, set_state: bool = False, **kwargs
    ) -> TensorDict:
        if set_state:
            start = self._given_latents(tensordict)
        else:
            index = torch.randint(
                len(self.start_latents),
                self.batch_size,
                generator=self._generator,
                device=self.device,
            )
            start = self.start_latents[index]
        flag = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            state=start["state"],
            belief=start["belief"],
            latent=torch.cat((start["state"], start["belief"]), -1),
            done=flag,
            terminated=flag.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _given_latents(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        if (
            tensordict is None
            or "state" not in tensordict.keys()
            or "belief" not in tensordict.keys()
        ):
            raise KeyError(
                'LatentImaginationEnv.reset(set_state=True) needs "state" and "belief" entries.'
            )
        start = tensordict.select("state", "belief")
        for key, spec in (
            ("state", self.state_spec["state"]),
            ("belief", self.state_spec["belief"]),
        ):
            if start[key].shape != spec.shape:
                raise ValueError(
                    f"LatentImaginationEnv.reset: {key} must have shape {tuple(spec.shape)}, "
                    f"got {tuple(start[key].shape)}."
                )
            if not torch.isfinite(start[key]).all():
                raise ValueError(f"LatentImaginationEnv.reset: {key} contains NaN or inf.")
        return start

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        never = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return out.update(terminated=never, done=never.clone())
