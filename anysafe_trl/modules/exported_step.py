"""One control step of a tracked safety filter as a `torch.export` program, for deployment."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from anysafe_trl._checks import require_count
from anysafe_trl.modules.safety_filter import LeastRestrictiveFilter

if TYPE_CHECKING:
    from anysafe_trl.transforms import LatentTracker

__all__ = ["SafetyFilterStep", "export_safety_filter", "load_exported_filter"]

# Where the exported step's filter reads the task action that the step takes as an input.
_PROPOSED_KEY = "proposed_action"


class SafetyFilterStep(torch.nn.Module):
    """A [`LatentTracker`][anysafe_trl.transforms.LatentTracker] update and a filter, on tensors.

    One call is one control step of a robot: the world model's posterior from the new
    observation, the previous action and the previous latent state (the tracker's
    ``observe`` call), then the
    [`LeastRestrictiveFilter`][anysafe_trl.modules.LeastRestrictiveFilter] on the task action
    proposed for it. Its inputs and outputs are plain tensors with a batch
    dimension, so that `torch.export` can trace it ([`export_safety_filter`][]) into a program
    that runs with torch alone.

    Where ``is_first`` is true, the row starts a new episode: the previous state and action are
    ignored, and the latent is the one
    [`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single] gives the
    observation. That is also how a constraint image becomes the constraint: its ``"latent"``
    with ``is_first`` true is what
    [`latent_safety_filter`][anysafe_trl.modules.latent_safety_filter] conditions on, so a
    robot changes its constraint at runtime by feeding another one.

    The filter runs with its own actor (or fallback), critic, threshold, switch margin and stop
    action; the task policy it was built with is left out, since the step takes the task action
    as an input. It must read nothing but the tracked latent and the constraint.

    Args:
        tracker: the tracker whose world model and latent key the step uses.
        shield: the filter whose fallback, check and threshold the step uses.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from anysafe_trl.modules import (
        ...     LeastRestrictiveFilter, make_constraint_actor, make_constraint_critic)
        >>> from anysafe_trl.transforms import LatentTracker
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> tracker = LatentTracker(
        ...     RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4)))
        >>> actor, critic = (make(12, 12, 1, hidden=(16,), constraint_embed=8)
        ...                  for make in (make_constraint_actor, make_constraint_critic))
        >>> task = TensorDictModule(lambda z: torch.zeros(*z.shape[:-1], 1), ["latent"], ["action"])
        >>> shield = LeastRestrictiveFilter(task, actor, critic, threshold=0.0)
        >>> step = SafetyFilterStep(tracker, shield)
        >>> pixels, proprio = torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 2)
        >>> first = torch.ones(1, 1, dtype=torch.bool)
        >>> constraint = step(pixels, proprio, torch.zeros(1, 1), *step.initial_state(), first,
        ...                   torch.zeros(1, 1), torch.zeros(1, 12))["latent"]
        >>> out = step(pixels, proprio, torch.zeros(1, 1), *step.initial_state(), first,
        ...            torch.ones(1, 1), constraint)
        >>> sorted(out)
        ['action', 'belief', 'filtered', 'latent', 'safety_value', 'state']
    """

    def __init__(self, tracker: LatentTracker, shield: LeastRestrictiveFilter) -> None:
        super().__init__()
        self.world_model = tracker.world_model
        self.latent_key = tracker.latent_key
        self.constraint_key = shield.constraint_key
        readable = {self.latent_key, self.constraint_key, shield.action_key}
        unread = sorted({*shield.actor.in_keys, *shield.critic.in_keys} - readable, key=str)
        if unread:
            raise ValueError(
                f"SafetyFilterStep: the filter's fallback or check reads {unread}; the step gives "
                f"it only the tracked latent {self.latent_key!r} and the constraint "
                f"{self.constraint_key!r}."
            )
        self.shield = LeastRestrictiveFilter(
            TensorDictModule(torch.nn.Identity(), [_PROPOSED_KEY], [shield.action_key]),
            shield.actor,
            shield.critic,
            threshold=shield.threshold,
            switch_margin=shield.switch_margin,
            constraint_key=shield.constraint_key,
            action_key=shield.action_key,
            stop_action=shield.stop_action,
        )

    def initial_state(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero ``state`` and ``belief`` for ``batch`` rows (what a first step ignores)."""
        zeros = self.world_model.initial_state(torch.Size([batch]))
        return zeros["state"], zeros["belief"]

    def forward(
        self,
        pixels: torch.Tensor,
        proprio: torch.Tensor | None,
        prev_action: torch.Tensor,
        state: torch.Tensor,
        belief: torch.Tensor,
        is_first: torch.Tensor,
        task_action: torch.Tensor,
        constraint: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """One tracked and filtered step.

        Args:
            pixels: ``uint8 [B, 3, H, W]`` camera images at the world model's size.
            proprio: ``[B, P]`` proprioception, or ``None`` for a world model without it.
            prev_action: ``[B, A]`` the action executed before this observation.
            state: ``[B, stoch_dim]`` the previous step's ``"state"``.
            belief: ``[B, deter_dim]`` the previous step's ``"belief"``.
            is_first: ``bool [B, 1]`` rows that start an episode.
            task_action: ``[B, A]`` the task policy's action for this step.
            constraint: ``[B, constraint_dim]`` the constraint's latent.

        Returns:
            ``"state"``, ``"belief"`` (to pass to the next step), ``"latent"``, the executed
            ``"action"``, the task action's ``"safety_value"`` and ``"filtered"``.
        """
        batch = pixels.shape[:1]
        window = TensorDict(
            pixels=pixels, prev_action=prev_action, is_init=is_first, batch_size=batch
        )
        if proprio is not None:
            window["proprio"] = proprio
        start = TensorDict(state=state, belief=belief, batch_size=batch)
        latents = self.world_model.observe(window.unsqueeze(-1), start, sample=False).squeeze(-1)
        inputs = TensorDict(batch_size=batch)
        inputs[self.latent_key] = latents["latent"]
        inputs[self.constraint_key] = constraint
        inputs[_PROPOSED_KEY] = task_action
        filtered = self.shield(inputs)
        return {
            "state": latents["state"],
            "belief": latents["belief"],
            "latent": latents["latent"],
            "action": filtered[self.shield.action_key],
            "safety_value": filtered[self.shield.value_key],
            "filtered": filtered[self.shield.filtered_key],
        }


def export_safety_filter(
    tracker: LatentTracker,
    shield: LeastRestrictiveFilter,
    path: str | os.PathLike,
    *,
    batch: int = 1,
    constraint_dim: int | None = None,
) -> Path:
    """Export one control step ([`SafetyFilterStep`][]) with `torch.export` and save it.

    The program is traced at a fixed ``batch`` and the world model's image size, with the
    filter's networks in eval mode (as the tracker puts the world model), and written
    atomically. It runs with torch alone: ``torch.export.load(path).module()`` takes the
    step's inputs in order and returns its outputs (a dict), with no import of this library,
    tensordict or torchrl ([`load_exported_filter`][] does the same with clearer errors).
    Exported, the world model does not check its inputs for NaN; a NaN latent makes the filter
    execute its stop action instead.

    Args:
        tracker: the tracker of the real env
            ([`latent_safety_filter`][anysafe_trl.modules.latent_safety_filter] returns it with
            the filter).
        shield: the filter.
        path: the ``.pt2`` file to write.
        batch: rows per call.
        constraint_dim: the constraint's size; by default the size of the filter's own
            constraint (the constraint latent that `latent_safety_filter` sets).

    Returns:
        The path written.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict.nn import TensorDictModule
        >>> from anysafe_trl.modules import (
        ...     LeastRestrictiveFilter, make_constraint_actor, make_constraint_critic)
        >>> from anysafe_trl.transforms import LatentTracker
        >>> from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> sizes = dict(hidden=(16,), constraint_embed=8)
        >>> shield = LeastRestrictiveFilter(
        ...     TensorDictModule(lambda z: torch.zeros(*z.shape[:-1], 1), ["latent"], ["action"]),
        ...     make_constraint_actor(12, 12, 1, **sizes),
        ...     make_constraint_critic(12, 12, 1, **sizes), threshold=0.0)
        >>> path = export_safety_filter(LatentTracker(model), shield, tempfile.mkdtemp() + "/f.pt2",
        ...                             constraint_dim=12)
        >>> step = torch.export.load(path).module()
        >>> out = step(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 2),
        ...            torch.zeros(1, 1), torch.zeros(1, 4), torch.zeros(1, 8),
        ...            torch.ones(1, 1, dtype=torch.bool), torch.ones(1, 1), torch.zeros(1, 12))
        >>> out["action"].shape, out["filtered"].dtype
        (torch.Size([1, 1]), torch.bool)
    """
    require_count(batch, "batch", "export_safety_filter")
    step = SafetyFilterStep(tracker, shield).eval()
    config = step.world_model.config
    state, belief = step.initial_state(batch)
    example = (
        torch.zeros(batch, 3, config.image_size, config.image_size, dtype=torch.uint8),
        torch.zeros(batch, config.proprio_dim) if config.proprio_dim else None,
        torch.zeros(batch, config.action_dim),
        state,
        belief,
        torch.ones(batch, 1, dtype=torch.bool),
        torch.zeros(batch, config.action_dim),
        torch.zeros(batch, _constraint_dim(shield, constraint_dim)),
    )
    program = torch.export.export(step, example, strict=False)
    path = Path(path)
    partial = path.with_name(f".{path.stem}.partial.pt2")
    torch.export.save(program, partial)
    os.replace(partial, path)
    return path


def load_exported_filter(path: str | os.PathLike) -> torch.nn.Module:
    """The step that [`export_safety_filter`][] wrote, ready to call.

    Args:
        path: the ``.pt2`` file.

    Returns:
        The step as a module: ``module(pixels, proprio, prev_action, state, belief, is_first,
        task_action, constraint)`` returns a dict of ``"state"``, ``"belief"``, ``"latent"``,
        ``"action"``, ``"safety_value"`` and ``"filtered"``.

    Examples:
        >>> import tempfile
        >>> load_exported_filter(tempfile.mkdtemp() + "/missing.pt2")
        Traceback (most recent call last):
        ...
        FileNotFoundError: load_exported_filter: no exported filter at .../missing.pt2.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_exported_filter: no exported filter at {path}.")
    try:
        program = torch.export.load(path)
    except (zipfile.BadZipFile, RuntimeError, KeyError, ValueError) as err:
        raise ValueError(
            f"load_exported_filter: {path} is not a whole torch.export program ({err})."
        ) from err
    return program.module()


def _constraint_dim(shield: LeastRestrictiveFilter, constraint_dim: int | None) -> int:
    """The constraint's size: as given, else the filter's own constraint's."""
    if constraint_dim is not None:
        require_count(constraint_dim, "constraint_dim", "export_safety_filter")
        return constraint_dim
    if shield.constraint is None:
        raise ValueError(
            "export_safety_filter: the filter has no constraint of its own; pass constraint_dim."
        )
    return shield.constraint.shape[-1]
