"""A fallback policy that takes the actor's action, or a candidate the critic values more."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["CriticRefinedActor"]


class CriticRefinedActor(TensorDictModuleBase):
    """The actor's action, or the candidate action the critic values above it.

    A deterministic actor is trained to maximise ``Q(z, a; c)`` but only tracks the critic's
    argmax approximately, and near the edge of the safe set the difference decides whether the
    fallback escapes: the critic may already know that a full turn is safe while the actor
    still turns by half. This module evaluates the critic at the actor's action and at ``K``
    fixed candidate actions, in one batch of ``K + 1``, and writes the best one:
    ``argmax over {pi(z; c), a_1, ..., a_K} of Q(z, a; c)``. A tie keeps the actor's action; a
    value that is NaN or infinite never wins, and where every value is, the actor's action is
    kept (a [`LeastRestrictiveFilter`][] then executes its stop action if that is not finite).
    Being a policy with the actor's inputs and output, it takes the actor's place in a filter.

    Args:
        actor: the fallback policy ``pi_safe(z; c)``, writing ``action_key``.
        critic: the safety critic, writing ``value_key`` from ``action_key`` and the actor's
            inputs.
        candidates: ``[K, action_dim]`` finite actions tried beside the actor's, for example
            ``torch.linspace(-1, 1, 9)[:, None]`` for one bounded action.
        action_key: key of the action (read by the critic, written by the actor and here).
        value_key: key the critic writes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> half_turn = TensorDictModule(
        ...     lambda z, c: torch.full((*z.shape[:-1], 1), 0.5), ["latent", "constraint"],
        ...     ["action"])
        >>> # a critic that values turning left with the sign of the latent's first entry
        >>> critic = TensorDictModule(
        ...     lambda z, a, c: z[..., :1] * a, ["latent", "action", "constraint"],
        ...     ["state_action_value"])
        >>> fallback = CriticRefinedActor(half_turn, critic, torch.tensor([[-1.0], [1.0]]))
        >>> td = TensorDict(latent=torch.tensor([[1.0], [-1.0], [0.0]]),
        ...                 constraint=torch.zeros(3, 2), batch_size=[3])
        >>> fallback(td)["action"].squeeze(-1).tolist()  # the last is a tie: the actor's
        [1.0, -1.0, 0.5]
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        critic: TensorDictModuleBase,
        candidates: torch.Tensor,
        *,
        action_key: str = "action",
        value_key: str = "state_action_value",
    ) -> None:
        super().__init__()
        if candidates.ndim != 2 or len(candidates) == 0:
            raise ValueError(
                "CriticRefinedActor: candidates must be [K, action_dim] with K >= 1, got shape "
                f"{tuple(candidates.shape)}."
            )
        if not candidates.isfinite().all():
            raise ValueError(
                f"CriticRefinedActor: candidates must be finite, got {candidates.tolist()}."
            )
        self.actor = actor
        self.critic = critic
        self.register_buffer("candidates", candidates.clone())
        self.action_key = action_key
        self.value_key = value_key
        self._critic_inputs = [key for key in critic.in_keys if key != action_key]
        self.in_keys = sorted({*actor.in_keys, *self._critic_inputs}, key=str)
        self.out_keys = [action_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the best of the actor's action and the candidates under the critic."""
        proposed = self.actor(tensordict.clone(False)).get(self.action_key)
        batch = proposed.shape[:-1]
        if proposed.shape[-1] != self.candidates.shape[-1]:
            raise ValueError(
                f"CriticRefinedActor: the actor's actions have {proposed.shape[-1]} entries, the "
                f"candidates {self.candidates.shape[-1]}."
            )
        candidates = self.candidates.to(proposed).reshape(
            len(self.candidates), *(1,) * len(batch), -1
        )
        actions = torch.cat((proposed[None], candidates.expand(-1, *proposed.shape)))
        inputs = tensordict.select(*self._critic_inputs).expand(len(actions), *batch).clone()
        values = self.critic(inputs.set(self.action_key, actions)).get(self.value_key)
        values = torch.where(values.isfinite(), values, torch.full_like(values, -torch.inf))
        best = values.argmax(0, keepdim=True).expand(1, *proposed.shape)
        return tensordict.set(self.action_key, actions.gather(0, best)[0])
