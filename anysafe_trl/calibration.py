"""Conformal calibration of the failure threshold ``delta``."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from anysafe_trl._checks import require_entries
from anysafe_trl.checkpoints import load_checkpoint, save_checkpoint

__all__ = [
    "CalibrationResult",
    "ThresholdTransform",
    "conformal_rank",
    "conformal_threshold",
    "failure_pair_scores",
    "one_row_per_group",
    "similar_pair_scores",
]

_CHECKPOINT_KIND = "calibration_result"


def conformal_rank(num_scores: int, alpha: float) -> int:
    """The finite-sample rank ``ceil((1 - alpha) (n + 1))`` of split conformal prediction.

    Args:
        num_scores: number of calibration scores ``n``.
        alpha: miscoverage level in ``(0, 1)`` (a float, or a one-element tensor).

    Returns:
        The 1-based rank ``k`` of the threshold among the sorted scores.

    Raises:
        TypeError: ``alpha`` is not a number.
        ValueError: ``alpha`` is outside ``(0, 1)``, or ``n`` is too small for the rank to exist
            (``k > n``: no finite threshold has the guarantee).

    Examples:
        >>> conformal_rank(99, 0.1)
        90
        >>> conformal_rank(10, 0.05)
        Traceback (most recent call last):
        ...
        ValueError: conformal_rank: 10 scores are too few for alpha = 0.05 (rank 11 > n = 10); ...
    """
    if isinstance(alpha, torch.Tensor):
        if alpha.numel() != 1:
            raise ValueError(
                f"conformal_rank: alpha must be one number, got a tensor of shape "
                f"{tuple(alpha.shape)}."
            )
        alpha = float(alpha)
    if isinstance(alpha, bool) or not isinstance(alpha, int | float):
        raise TypeError(f"conformal_rank: alpha must be a number, got {type(alpha).__name__}.")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"conformal_rank: alpha must be in (0, 1), got {alpha!r}.")
    if not isinstance(num_scores, int) or num_scores < 1:
        raise ValueError(f"conformal_rank: num_scores must be an int >= 1, got {num_scores!r}.")
    rank = math.ceil((1.0 - alpha) * (num_scores + 1) - 1e-9)
    if rank > num_scores:
        needed = math.ceil((1.0 - alpha) / alpha - 1e-9)
        raise ValueError(
            f"conformal_rank: {num_scores} scores are too few for alpha = {alpha} "
            f"(rank {rank} > n = {num_scores}); at least {needed} are needed."
        )
    return rank


def conformal_threshold(scores: torch.Tensor, alpha: float) -> torch.Tensor:
    """Class-conditional split-conformal threshold: the ``ceil((1 - alpha)(n + 1))``-th score.

    With ``scores`` the nonconformity scores ``s_j = -cos(P(z_j), P(z_j'))`` of ``n``
    calibration pairs labelled similar (one pair per independent draw, exchangeable with test
    pairs), a new similar pair's score is at most the threshold with probability at least
    ``1 - alpha``. A rank beyond ``n`` is an error, never clamped to the largest score.

    Args:
        scores: 1-D tensor of finite scores, on any device.
        alpha: miscoverage level in ``(0, 1)``.

    Returns:
        The threshold ``delta``, a 0-d tensor on the scores' device.

    Raises:
        ValueError: ``scores`` is not 1-D, is empty, holds NaN or inf, or is too short for
            ``alpha`` (see [`conformal_rank`][]).

    Examples:
        >>> import torch
        >>> scores = torch.arange(1.0, 100.0)  # 1, 2, ..., 99
        >>> conformal_threshold(scores, alpha=0.1)
        tensor(90.)
    """
    if scores.ndim != 1:
        raise ValueError(
            f"conformal_threshold: scores must be 1-D, got shape {tuple(scores.shape)}."
        )
    if scores.numel() == 0:
        raise ValueError("conformal_threshold: no scores given.")
    if not torch.isfinite(scores).all():
        raise ValueError("conformal_threshold: scores contain NaN or inf.")
    rank = conformal_rank(scores.numel(), alpha)
    return scores.kthvalue(rank).values


def similar_pair_scores(
    rows: TensorDictBase,
    margin: nn.Module,
    *,
    eps: float,
    num_pairs: int,
    similar: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    label_key: str = "label",
    group_key: str | None = "episode",
    constraint_mask: torch.Tensor | None = None,
    seed: int = 0,
    encode: Callable[[TensorDictBase], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Nonconformity scores ``l(z; z_c)`` of disjoint similar pairs, no image used twice.

    One row is drawn at random from each group of rows sharing a ``group_key`` value (by
    default an episode: its frames are not independent of each other, and the posterior and
    single-image latents of one image share it too), among the group's rows that
    ``constraint_mask`` allows if it has any ([`one_row_per_group`][]). The drawn rows are
    visited in a random order; each one not used yet that ``constraint_mask`` allows becomes
    a constraint ``z_c`` and is paired with a row drawn uniformly among the unused rows that
    ``similar`` accepts (for Dubins,
    [`dubins_positions_within`][anysafe_trl.tasks.dubins.dubins_positions_within]); its score is
    ``l(z; z_c)``. A row without an unused similar row is skipped. So no image, and no group, enters
    two pairs.

    The guarantee this serves: if groups are independent draws, ``P(l(z; z_c) <= delta | z
    similar to z_c) >= 1 - alpha`` for a new constraint drawn like these (an allowed image of
    a new episode) and a new state drawn among the states similar to it, with ``delta`` from
    [`conformal_threshold`][] on these scores. Restricting the constraints to the kind of
    image users will show (``constraint_mask``) keeps rare images no one shows as a
    constraint (a car half out of view) from setting ``delta``, which at a small ``alpha`` is
    decided by a handful of the largest scores. The pairs are independent up to sampling
    without replacement: each pair removes its two groups from the candidates of the later
    ones, so as the pool empties, rows in sparse regions of the label space find no partner
    more often; keep ``num_pairs`` at most half the number of groups. The bound says nothing
    for states or constraints drawn otherwise (a filter's evaluation grid, say): measure the
    recall there.

    Args:
        rows: ``"latent"``, ``label_key`` and ``group_key`` entries (a held-out split).
        margin: maps ``(latent, constraint_latent)`` to margins ``[..., 1]``.
        eps: the similarity radius ``similar`` applies (stored with the result; checked > 0).
        num_pairs: similar pairs to keep.
        similar: ``similar(label, other) -> bool``, broadcasting one label against many.
        label_key: key of the labels ``similar`` compares.
        group_key: key whose equal values mark rows that may not be used twice (an episode,
            an image); ``None`` makes every row its own group (independent rows).
        constraint_mask: optional boolean ``[len(rows)]``, ``True`` on the rows that may be a
            pair's constraint (the other rows can only be its state); any row if ``None``.
        seed: seed of the draws.
        encode: maps the rows of the chosen pairs to their latents ``[n, latent_dim]``; by
            default their ``"latent"`` entry is read. The pairs are drawn from the labels
            alone, so with ``encode`` the rows need no ``"latent"`` entry and only the images
            of the chosen pairs are encoded (for example with
            [`row_latents`][anysafe_trl.modules.row_latents] on
            [`labelled_rows`][anysafe_trl.modules.labelled_rows]).

    Returns:
        The ``num_pairs`` scores, a 1-D tensor.

    Raises:
        KeyError: the rows lack ``"latent"`` (without ``encode``), ``label_key`` or
            ``group_key``.
        ValueError: ``eps`` or ``num_pairs`` is not positive, or ``constraint_mask`` is not a
            boolean tensor of shape ``[len(rows)]``.
        RuntimeError: the groups give fewer than ``num_pairs`` disjoint similar pairs.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.modules import CosineMargin
        >>> from anysafe_trl.tasks.dubins import dubins_positions_within
        >>> state = torch.rand(400, 3)
        >>> rows = TensorDict(latent=state[:, :2] + 1.0, label=state, batch_size=[400])
        >>> margin = CosineMargin(torch.nn.Identity())
        >>> similar_pair_scores(rows, margin, eps=0.3, num_pairs=50, group_key=None,
        ...                     similar=dubins_positions_within(0.3)).shape
        torch.Size([50])
    """
    if not eps > 0 or num_pairs < 1:
        raise ValueError(
            f"similar_pair_scores: eps and num_pairs must be positive, got {eps}, {num_pairs}."
        )
    keys = (label_key,) if encode is not None else ("latent", label_key)
    require_entries(rows, keys if group_key is None else (*keys, group_key), "similar_pair_scores")
    if constraint_mask is None:
        constraint_mask = torch.ones(rows.shape[0], dtype=torch.bool)
    if constraint_mask.dtype != torch.bool or constraint_mask.shape != rows.shape[:1]:
        raise ValueError(
            f"similar_pair_scores: constraint_mask must be a bool tensor of shape "
            f"[{rows.shape[0]}], got {constraint_mask.dtype} of shape "
            f"{tuple(constraint_mask.shape)}."
        )
    generator = torch.Generator().manual_seed(seed)
    candidates = one_row_per_group(rows, group_key, generator, prefer=constraint_mask)
    order = candidates[torch.randperm(candidates.numel(), generator=generator)]
    labels = rows[label_key][order]
    may_constrain = constraint_mask[order]
    unused = torch.ones(order.numel(), dtype=torch.bool)
    states, constraints = [], []
    for position in range(order.numel()):
        if len(states) == num_pairs:
            break
        if not (unused[position] and may_constrain[position]):
            continue
        unused[position] = False
        partners = (similar(labels[position], labels) & unused).nonzero().squeeze(-1)
        if partners.numel() == 0:
            continue
        partner = partners[torch.randint(partners.numel(), (1,), generator=generator)]
        unused[partner] = False
        states.append(order[partner])
        constraints.append(order[position : position + 1])
    if len(states) < num_pairs:
        raise RuntimeError(
            f"similar_pair_scores: {candidates.numel()} groups give only {len(states)} of "
            f"{num_pairs} disjoint similar pairs ({int(may_constrain.sum())} may be a "
            "constraint); use more groups (episodes), fewer pairs or a larger eps."
        )
    chosen = torch.cat((*states, *constraints))
    with torch.no_grad():
        latents = rows["latent"][chosen] if encode is None else encode(rows[chosen])
        return margin(latents[:num_pairs], latents[num_pairs:]).squeeze(-1)


def one_row_per_group(
    rows: TensorDictBase,
    group_key: str | None,
    generator: torch.Generator | None = None,
    *,
    prefer: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices of one row drawn uniformly from each group of rows sharing a ``group_key`` value.

    Args:
        rows: the rows; ``group_key`` must be a 1-D entry when given.
        group_key: the grouping entry; ``None`` keeps every row (each its own group).
        generator: source of the draws.
        prefer: optional boolean ``[len(rows)]``; a group with preferred rows gives one of
            them (uniformly), a group without any gives any of its rows.

    Returns:
        Row indices, one per group, in increasing group order.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(episode=torch.tensor([0, 0, 0, 1, 1, 5]), batch_size=[6])
        >>> picked = one_row_per_group(rows, "episode")
        >>> rows["episode"][picked].tolist()
        [0, 1, 5]
    """
    if group_key is None:
        return torch.arange(rows.shape[0])
    groups = rows[group_key]
    if groups.ndim != 1:
        raise ValueError(
            f"one_row_per_group: {group_key!r} must be 1-D, got shape {tuple(groups.shape)}."
        )
    keys = torch.rand(groups.shape, generator=generator, dtype=torch.float64)
    if prefer is not None:
        keys = keys + (~prefer).double()  # every preferred row sorts before the others
    # Sort by a random key, then stably by group: the first row of each group is a uniform draw.
    shuffled = keys.argsort()
    by_group = shuffled[groups[shuffled].argsort(stable=True)]
    first = torch.ones(by_group.numel(), dtype=torch.bool)
    first[1:] = groups[by_group][1:] != groups[by_group][:-1]
    return by_group[first]


def failure_pair_scores(
    rows: TensorDictBase,
    constraints: TensorDictBase,
    margin: nn.Module,
    *,
    in_failure: Callable[[TensorDictBase, TensorDictBase], torch.Tensor],
    group_key: str | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """Nonconformity scores ``l(z; z_c)`` of states inside the failure set each constraint shows.

    The calibration of the runtime question "is this state in the failure the image shows?":
    for every constraint (each an independent draw of the constraint distribution, e.g. an
    image of objects packed into a random region), one state is drawn uniformly among the held-out
    rows that ``in_failure`` puts inside that constraint's failure set, and its score is the
    margin to the constraint's latent. Constraints with no such row are skipped. Rows sharing
    a ``group_key`` value are used at most once: group by episode, so that no episode (and no
    image of it) enters two pairs, since the frames of one episode are not independent draws.
    Split conformal prediction on these scores bounds the probability that a new failure
    state, drawn the same way for a new constraint, is missed:
    ``P(l(z; z_c) > delta | z in the failure of c) <= alpha``.

    Args:
        rows: held-out states: ``"latent"`` and whatever ``in_failure`` reads.
        constraints: the constraints: ``"latent"`` and whatever ``in_failure`` reads.
        margin: maps ``(latent, constraint_latent)`` to margins ``[..., 1]``.
        in_failure: ``in_failure(rows, constraint) -> bool [len(rows)]``, with ``constraint``
            one row of ``constraints``.
        group_key: optional key of ``rows`` whose equal values mark rows of one episode.
        seed: seed of the draws.

    Returns:
        One score per constraint that has a failure state, a 1-D tensor.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.modules import CosineMargin
        >>> xy = torch.rand(300, 2)
        >>> rows = TensorDict(latent=xy + 1.0, xy=xy, batch_size=[300])
        >>> centres = torch.rand(40, 2)
        >>> constraints = TensorDict(latent=centres + 1.0, xy=centres, batch_size=[40])
        >>> def near(rows, constraint):
        ...     return (rows["xy"] - constraint["xy"]).norm(dim=-1) < 0.1
        >>> scores = failure_pair_scores(rows, constraints, CosineMargin(torch.nn.Identity()),
        ...                              in_failure=near)
        >>> len(scores) <= 40, bool((scores < -0.9).all())
        (True, True)
    """
    for name, data in (("rows", rows), ("constraints", constraints)):
        if "latent" not in data.keys():
            raise KeyError(f"failure_pair_scores: {name} have no 'latent' entry.")
    if group_key is not None and group_key not in rows.keys():
        raise KeyError(f"failure_pair_scores: rows have no {group_key!r} entry.")
    generator = torch.Generator().manual_seed(seed)
    groups = rows[group_key] if group_key is not None else torch.arange(rows.shape[0])
    used = torch.zeros(rows.shape[0], dtype=torch.bool)
    chosen, kept = [], []
    for index in range(constraints.shape[0]):
        candidates = (in_failure(rows, constraints[index]) & ~used).nonzero().squeeze(-1)
        if candidates.numel() == 0:
            continue
        pick = candidates[torch.randint(candidates.numel(), (1,), generator=generator)]
        used |= groups == groups[pick]
        chosen.append(pick)
        kept.append(index)
    if not kept:
        raise RuntimeError("failure_pair_scores: no constraint has a row in its failure set.")
    first, second = torch.cat(chosen), torch.tensor(kept)
    with torch.no_grad():
        return margin(rows["latent"][first], constraints["latent"][second]).squeeze(-1)


@dataclass(frozen=True)
class CalibrationResult:
    """A calibrated threshold and what it was calibrated on.

    Args:
        delta: the threshold; the failure set is ``{z : l(z; z_c) <= delta}``.
        alpha: miscoverage level.
        eps: similarity radius that labelled the calibration pairs.
        num_scores: number of calibration scores ``n``.
        split: dataset split of the calibration pairs.
        projector: identifier of the projector the margins came from (the recipes write its
            checkpoint's SHA-256, which does not change when a run folder is copied).

    Examples:
        >>> import tempfile, torch
        >>> result = CalibrationResult.fit(torch.arange(99.0), alpha=0.1, eps=0.5,
        ...                                split="calibration", projector="p.pt")
        >>> result.delta
        89.0
        >>> path = tempfile.mkdtemp() + "/delta.pt"
        >>> result.save(path)
        >>> CalibrationResult.load(path) == result
        True
    """

    delta: float
    alpha: float
    eps: float
    num_scores: int
    split: str
    projector: str

    @classmethod
    def fit(
        cls, scores: torch.Tensor, *, alpha: float, eps: float, split: str, projector: str
    ) -> CalibrationResult:
        """Calibrate ``delta`` on ``scores`` with [`conformal_threshold`][]."""
        delta = conformal_threshold(scores, alpha)
        return cls(float(delta), float(alpha), float(eps), scores.numel(), split, projector)

    def save(self, path: str | os.PathLike) -> None:
        """Write the result atomically as a library checkpoint."""
        save_checkpoint(path, _CHECKPOINT_KIND, {"result": asdict(self)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> CalibrationResult:
        """Read a result written by [`save`][]; a ``CheckpointError`` if it is not one."""
        return cls(**load_checkpoint(path, _CHECKPOINT_KIND)["result"])


class ThresholdTransform(Transform):
    """Apply a calibrated threshold: ``unsafe = value <= delta`` and ``value - delta``.

    Reads a margin or a safety value and writes a boolean ``unsafe`` flag and the signed
    distance to the threshold (positive: outside the failure set). On an env it labels every
    step; on a replay buffer, every sample.

    Args:
        result: the calibration (or any object with a ``delta``).
        in_key: the value read (``"margin"`` or a safety value).
        unsafe_key: key of the flag.
        distance_key: key of the signed distance.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> result = CalibrationResult(-0.8, 0.1, 0.5, 100, "calibration", "p.pt")
        >>> values = TensorDict(margin=torch.tensor([[-0.9], [0.2]]), batch_size=[2])
        >>> out = ThresholdTransform(result)(values)
        >>> out["unsafe"].squeeze(-1).tolist(), out["threshold_distance"].squeeze(-1)
        ([True, False], tensor([-0.1000,  1.0000]))
    """

    def __init__(
        self,
        result: CalibrationResult,
        *,
        in_key: str = "margin",
        unsafe_key: str = "unsafe",
        distance_key: str = "threshold_distance",
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[unsafe_key, distance_key])
        self.result = result
        self.register_buffer("delta", torch.tensor(float(result.delta)))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        value = next_tensordict.get(self.in_keys[0])
        distance = value - self.delta.to(value.device)
        next_tensordict.set(self.out_keys[0], distance <= 0)
        next_tensordict.set(self.out_keys[1], distance)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Label sampled data (replay-buffer use)."""
        return self._call(tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the flag and the distance, shaped like the value read."""
        value_spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Categorical(
            2, value_spec.shape, dtype=torch.bool, device=value_spec.device
        )
        observation_spec[self.out_keys[1]] = Unbounded(value_spec.shape, device=value_spec.device)
        return observation_spec
