"""Constraint relabelling: any dataset latent becomes a training constraint."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["ConstraintRelabel"]


class ConstraintRelabel(Transform):
    """Draw a constraint latent ``z_c`` from a bank and write the margins to it.

    AnySafe trains its filter on constraints relabelled from the world model's own data: any
    latent in the bank is a possible test-time constraint. This transform writes

    - ``constraint_latent_key``: the drawn ``z_c`` (the margin is always computed from it);
    - ``constraint_key``: the representation the policy and critic are conditioned on,
      ``condition(z_c)`` (raw ``z_c`` by default; a projector or a nearest-prototype map give the
      paper's other conditioning variants);
    - ``margin_key``: ``l(z; z_c)`` of the current latent, and under ``"next"`` of the next one.

    It works in both places torchrl uses transforms. On an env, ``reset`` draws a new constraint
    for every episode that starts (only those under a partial reset) and ``step`` carries it.
    On a replay buffer, ``forward`` (called at sample time) draws a new constraint for every
    sampled transition and recomputes both margins, so one stored transition serves many
    constraints.

    Args:
        bank: constraint latents ``[N, latent_dim]`` to draw from.
        margin: module mapping ``(latent, constraint_latent)`` to margins ``[..., 1]``, for
            example [`CosineMargin`][anysafe_trl.modules.CosineMargin] (its output shape is
            checked).
        condition: maps ``z_c`` to the conditioning representation; identity when ``None``.
        latent_key: key of the latent.
        constraint_latent_key: key ``z_c`` is written to.
        constraint_key: key the conditioning representation is written to.
        margin_key: key the margin is written to.
        seed: seed of the draws.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from anysafe_trl.envs import LatentImaginationEnv
        >>> from anysafe_trl.modules import CosineMargin
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> bank = model.initial_state(torch.Size([10])).apply(torch.randn_like)
        >>> latents = torch.cat((bank["state"], bank["belief"]), -1)
        >>> env = TransformedEnv(
        ...     LatentImaginationEnv(model, bank, num_envs=3, seed=0),
        ...     ConstraintRelabel(latents, CosineMargin(torch.nn.Identity()), seed=0))
        >>> check_env_specs(env)
        >>> rollout = env.rollout(4)
        >>> rollout["next", "margin"].shape, rollout["constraint"].shape
        (torch.Size([3, 4, 1]), torch.Size([3, 4, 12]))
    """

    def __init__(
        self,
        bank: torch.Tensor,
        margin: nn.Module,
        *,
        condition: nn.Module | None = None,
        latent_key: str = "latent",
        constraint_latent_key: str = "constraint_latent",
        constraint_key: str = "constraint",
        margin_key: str = "margin",
        seed: int | None = None,
    ) -> None:
        if bank.ndim != 2 or bank.shape[0] < 1:
            raise ValueError(
                "ConstraintRelabel: bank must have shape [N >= 1, latent_dim], "
                f"got {tuple(bank.shape)}."
            )
        if not torch.isfinite(bank).all():
            raise ValueError("ConstraintRelabel: bank contains NaN or inf.")
        super().__init__(
            in_keys=[latent_key], out_keys=[constraint_latent_key, constraint_key, margin_key]
        )
        self.register_buffer("bank", bank.detach().clone())
        self.margin = margin
        self.condition = condition if condition is not None else nn.Identity()
        self.latent_key = latent_key
        self.constraint_latent_key = constraint_latent_key
        self.constraint_key = constraint_key
        self.margin_key = margin_key
        self._generator = torch.Generator(device=bank.device)
        self._generator.manual_seed(
            seed if seed is not None else int(torch.empty((), dtype=torch.int64).random_())
        )

    @torch.no_grad()
    def draw(self, shape: torch.Size) -> torch.Tensor:
        """Constraint latents of ``shape`` drawn uniformly from the bank."""
        index = torch.randint(
            len(self.bank), shape, generator=self._generator, device=self.bank.device
        )
        return self.bank[index]

    @torch.no_grad()
    def _label(self, tensordict: TensorDictBase, constraint: torch.Tensor) -> None:
        """Write ``z_c``, its conditioning representation and the margin into ``tensordict``."""
        latent = tensordict.get(self.latent_key, None)
        if latent is None:
            raise KeyError(
                f"ConstraintRelabel: no {self.latent_key!r} to compute margins of; the data has "
                f"{sorted(map(str, tensordict.keys(True, True)))}. Set latent_key."
            )
        margin = self._margin(latent, constraint)
        tensordict.set(self.constraint_latent_key, constraint)
        tensordict.set(self.constraint_key, self.condition(constraint))
        tensordict.set(self.margin_key, margin)

    def _margin(self, latent: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """The margin module's output, checked to be ``[..., 1]``; errors name both widths."""
        try:
            margin = self.margin(latent, constraint)
        except RuntimeError as err:
            raise ValueError(
                f"ConstraintRelabel: the margin module fails on latents of width "
                f"{latent.shape[-1]} against the bank's constraints of width "
                f"{constraint.shape[-1]}: {err}"
            ) from err
        if not isinstance(margin, torch.Tensor) or margin.shape != (*latent.shape[:-1], 1):
            raise ValueError(
                f"ConstraintRelabel: the margin module must return [..., 1] margins, shape "
                f"{(*latent.shape[:-1], 1)} here, got "
                f"{tuple(margin.shape) if isinstance(margin, torch.Tensor) else type(margin)}."
            )
        return margin

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        constraint = self.draw(tensordict_reset.batch_size)
        previous = None if tensordict is None else tensordict.get(self.constraint_latent_key, None)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if previous is not None and mask is not None:
            constraint = torch.where(
                mask.reshape(*mask.shape[: previous.ndim - 1], 1), constraint, previous
            )
        self._label(tensordict_reset, constraint.to(tensordict_reset.device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._label(next_tensordict, tensordict.get(self.constraint_latent_key))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabel sampled transitions with new constraints (replay-buffer use)."""
        constraint = self.draw(tensordict.batch_size).to(tensordict.device)
        self._label(tensordict, constraint)
        if "next" in tensordict.keys():
            self._label(tensordict.get("next"), constraint)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the constraint latent, its representation and the margin to the specs.

        Raises:
            KeyError: the env does not observe ``latent_key``.
            ValueError: the margin module does not map the env's latent and a bank entry to
                one margin (for example a latent and a bank of different widths).
        """
        shape, device = observation_spec.shape, observation_spec.device
        latent_dim = self.bank.shape[-1]
        if self.latent_key not in observation_spec.keys(True, True):
            raise KeyError(
                f"ConstraintRelabel: the env has no {self.latent_key!r} observation (it has "
                f"{sorted(map(str, observation_spec.keys(True, True)))}). Set latent_key, or "
                "add the transform that writes the latent first."
            )
        latent_spec = observation_spec[self.latent_key]
        with torch.no_grad():  # one latent against one bank entry: the widths must agree
            probe = latent_spec.zero().reshape(-1, latent_spec.shape[-1])[:1]
            self._margin(probe.to(self.bank.device), self.bank[:1])
        condition_dim = self.condition(self.bank[:1]).shape[-1]
        observation_spec[self.constraint_latent_key] = Unbounded(
            (*shape, latent_dim), device=device
        )
        observation_spec[self.constraint_key] = Unbounded((*shape, condition_dim), device=device)
        observation_spec[self.margin_key] = Unbounded((*shape, 1), device=device)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(bank={tuple(self.bank.shape)}, latent_key={self.latent_key!r}, "
            f"constraint_key={self.constraint_key!r}, margin_key={self.margin_key!r})"
        )
