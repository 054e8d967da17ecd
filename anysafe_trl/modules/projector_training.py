"""Training of the failure projector on latent pairs with ground-truth similarity labels."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers import Logger

from anysafe_trl._checks import require_counts, require_entries, require_positive
from anysafe_trl.checkpoints import load_state_strict
from anysafe_trl.modules.projector import FailureProjector, OccupancyFeatures
from anysafe_trl.resumable_training import (
    ResumableTraining,
    callable_fingerprint,
    load_finished_checkpoint,
    tensor_fingerprint,
)

if TYPE_CHECKING:
    from anysafe_trl.world_models import RSSMWorldModel

__all__ = [
    "ProjectorTrainingConfig",
    "labelled_latents",
    "labelled_rows",
    "load_projector",
    "pair_correlation",
    "row_latents",
    "train_projector",
]

CHECKPOINT_KIND = "failure_projector"
Similarity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class ProjectorTrainingConfig:
    """Architecture and optimisation of the failure projector.

    Args:
        out_dim: size of the projection.
        hidden: widths of the hidden layers.
        steps: Adam steps.
        batch_size: pairs per step.
        lr: learning rate.
        seed: seed of initialisation and pair sampling.
        occupancy_bandwidth: end the projector in
            [`OccupancyFeatures`][anysafe_trl.modules.OccupancyFeatures] of this bandwidth: the
            MLP's ``out_dim`` outputs are then object positions (``out_dim / 2`` objects) and the
            projected cosine is
            [`object_occupancy_similarity`][anysafe_trl.modules.object_occupancy_similarity] of the
            predicted scenes. Use it with that label, at the label's bandwidth.

    Examples:
        >>> ProjectorTrainingConfig(steps=100).out_dim
        32
    """

    out_dim: int = 32
    hidden: tuple[int, ...] = (512,)
    steps: int = 3000
    batch_size: int = 512
    lr: float = 1e-3
    seed: int = 0
    occupancy_bandwidth: float | None = None

    def __post_init__(self) -> None:
        require_counts(self, "out_dim", "steps", "batch_size")
        require_positive(self, "lr")
        if self.occupancy_bandwidth is not None:
            require_positive(self, "occupancy_bandwidth")
            if self.out_dim % 2:
                raise ValueError(
                    "ProjectorTrainingConfig: with occupancy_bandwidth, out_dim holds (x, y) "
                    f"positions and must be even, got {self.out_dim}."
                )

    def build(self, latent_dim: int) -> FailureProjector:
        """The untrained projector these settings describe, for latents of ``latent_dim``."""
        head = None
        if self.occupancy_bandwidth is not None:
            head = OccupancyFeatures(self.occupancy_bandwidth)
        return FailureProjector(latent_dim, self.out_dim, self.hidden, head=head)


def _pairs(
    rows: TensorDictBase,
    count: int,
    generator: torch.Generator,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    if weights is None:
        first = torch.randint(rows.shape[0], (count,), generator=generator)
        second = torch.randint(rows.shape[0], (count,), generator=generator)
        return first, second
    drawn = torch.multinomial(weights, 2 * count, replacement=True, generator=generator)
    return drawn[:count], drawn[count:]


def pair_correlation(
    projector: torch.nn.Module,
    rows: TensorDictBase,
    *,
    similarity: Similarity,
    label_key: str = "label",
    num_pairs: int = 8192,
    seed: int = 0,
) -> float:
    """Pearson correlation between ``cos(P z_i, P z_j)`` and the labels of random row pairs.

    Args:
        projector: the projector (``nn.Identity()`` for raw latents).
        rows: ``"latent"`` and ``label_key`` entries.
        similarity: ground-truth similarity of two labels.
        label_key: key of the labels.
        num_pairs: pairs drawn.
        seed: seed of the draw.

    Returns:
        The correlation, in ``[-1, 1]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from anysafe_trl.tasks.dubins import dubins_position_similarity
        >>> state = torch.rand(500, 3)
        >>> rows = TensorDict(latent=torch.cat((state[:, :2], torch.ones(500, 1)), -1), label=state,
        ...                   batch_size=[500])
        >>> # raw xy already carries position
        >>> pair_correlation(torch.nn.Identity(), rows, similarity=dubins_position_similarity) > 0.5
        True
    """
    first, second = _pairs(rows, num_pairs, torch.Generator().manual_seed(seed))
    with torch.no_grad():
        cosine = F.cosine_similarity(
            projector(rows["latent"][first]), projector(rows["latent"][second]), dim=-1
        )
    label = similarity(rows[label_key][first], rows[label_key][second])
    return float(torch.corrcoef(torch.stack((cosine, label)))[0, 1])


@torch.no_grad()
def labelled_rows(
    rows: TensorDictBase, *, label_key: str, single_images: bool = True
) -> TensorDict:
    """The rows [`labelled_latents`][] gives, without their latents.

    Every row of ``rows`` appears once as a posterior row and, with ``single_images``, once
    more as a single-image row. A pair or calibration draw that needs only the labels can be
    made on these, and [`row_latents`][] then computes the latents of the rows it chose.

    Args:
        rows: dataset rows with ``"episode"`` and ``label_key`` entries.
        label_key: the label carried along.
        single_images: add the single-image rows.

    Returns:
        ``label_key``, ``"single_image"``, ``"episode"`` and ``"image"`` (the index of the
        source row), the posterior rows first.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rows = TensorDict(episode=torch.tensor([0, 0, 1]), label=torch.rand(3, 2),
        ...                   batch_size=[3])
        >>> labelled = labelled_rows(rows, label_key="label")
        >>> labelled["image"].tolist(), labelled["single_image"].tolist()
        ([0, 1, 2, 0, 1, 2], [False, False, False, True, True, True])
    """
    require_entries(rows, ("episode", label_key), "labelled_rows")
    count = rows.shape[0]
    kinds = (False, True) if single_images else (False,)
    return torch.cat(
        [
            TensorDict(
                {
                    label_key: rows[label_key][:],
                    "single_image": torch.full((count,), single),
                    "episode": rows["episode"][:],
                    "image": torch.arange(count),
                },
                batch_size=[count],
            )
            for single in kinds
        ]
    )


@torch.no_grad()
def row_latents(
    world_model: RSSMWorldModel,
    rows: TensorDictBase,
    labelled: TensorDictBase,
    *,
    chunk: int = 2048,
) -> torch.Tensor:
    """Latents of [`labelled_rows`][] entries, computing only what they need.

    A posterior row's latent is filtered through its episode up to its own frame
    ([`observe_episodes`][anysafe_trl.world_models.RSSMWorldModel.observe_episodes] on the
    episode's frames up to the last one asked for; filtering is causal, so the later frames
    would not change it). A single-image row's latent is its image alone
    ([`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single]).

    Args:
        world_model: the frozen world model.
        rows: the dataset rows the ``labelled`` entries point into (whole episodes, episodes
            contiguous, with the observation keys, ``"prev_action"`` and ``"episode"``).
        labelled: ``"image"`` and ``"single_image"`` entries, any subset of
            ``labelled_rows(rows, ...)`` in any order.
        chunk: single images encoded at once.

    Returns:
        ``[len(labelled), latent_dim]`` latents, in ``labelled``'s order.
    """
    require_entries(labelled, ("image", "single_image"), "row_latents")
    images, single = labelled["image"], labelled["single_image"]
    computed = []
    if single.any():
        keys = ["pixels", "proprio"] if world_model.config.proprio_dim else ["pixels"]
        encoded = [
            world_model.encode_single(rows[part].select(*keys).to_tensordict())["latent"]
            for part in images[single].split(chunk)
        ]
        computed.append((single, torch.cat(encoded)))
    if (~single).any():
        prefix, position = _episode_prefixes(rows["episode"][:], images[~single])
        history = rows if len(prefix) == rows.shape[0] else rows[prefix]
        computed.append((~single, world_model.observe_episodes(history)["latent"][position]))
    if not computed:
        return torch.empty(0, world_model.config.latent_dim)
    latents = computed[0][1].new_empty(len(labelled), world_model.config.latent_dim)
    for mask, values in computed:
        latents[mask] = values
    return latents


def _episode_prefixes(
    episodes: torch.Tensor, wanted: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of each episode up to its last ``wanted`` row, and where each wanted row lands.

    Returns ``(prefix, position)``: the indices of the rows to filter (episodes in order, each
    cut after its last wanted row) and the index of each wanted row within them.
    """
    _, episode_of, lengths = torch.unique_consecutive(
        episodes, return_inverse=True, return_counts=True
    )
    starts = lengths.cumsum(0) - lengths
    last = torch.full_like(lengths, -1).scatter_reduce(0, episode_of[wanted], wanted, reduce="amax")
    needed = (last >= 0).nonzero().squeeze(-1)
    kept = last[needed] - starts[needed] + 1
    first_kept = kept.cumsum(0) - kept
    within = torch.arange(int(kept.sum())) - first_kept.repeat_interleave(kept)
    prefix = starts[needed].repeat_interleave(kept) + within
    offset = torch.zeros_like(lengths)
    offset[needed] = first_kept
    position = offset[episode_of[wanted]] + wanted - starts[episode_of[wanted]]
    return prefix, position


def labelled_latents(
    world_model: RSSMWorldModel,
    rows: TensorDictBase,
    *,
    label_key: str,
    single_images: bool = True,
    chunk: int = 2048,
) -> TensorDict:
    """Latents of dataset rows with their labels, to train or calibrate a projector on.

    Every row gives its posterior latent (with the episode's history,
    [`observe_episodes`][anysafe_trl.world_models.RSSMWorldModel.observe_episodes]) and, with
    ``single_images``, also the latent of its image alone
    ([`encode_single`][anysafe_trl.world_models.RSSMWorldModel.encode_single]). Constraint images
    and evaluation grids are single images, so a projector and a threshold that should serve them
    need both kinds. Where only some of these rows are needed, draw them on
    [`labelled_rows`][] and compute their latents with [`row_latents`][].

    Args:
        world_model: the frozen world model.
        rows: whole episodes with the observation keys, ``"prev_action"``, ``"episode"`` and
            ``label_key``.
        single_images: add the single-image latents.
        label_key: the label carried along (for the similarity).
        chunk: single images encoded at once.

    Returns:
        ``"latent"``, ``label_key``, ``"single_image"`` (``True`` on single-image rows),
        ``"episode"`` and ``"image"`` (the index of the source row, shared by an image's two
        latents), the posterior rows first.
    """
    labelled = labelled_rows(rows, label_key=label_key, single_images=single_images)
    return labelled.set("latent", row_latents(world_model, rows, labelled, chunk=chunk))


def train_projector(
    train_rows: TensorDictBase,
    config: ProjectorTrainingConfig,
    output: str | os.PathLike | None = None,
    *,
    similarity: Similarity,
    label_key: str = "label",
    row_weights: torch.Tensor | None = None,
    checkpoint_every: int = 1000,
    logger: Logger | None = None,
    progress: bool = True,
) -> FailureProjector:
    """Fit ``cos(P(z_i), P(z_j))`` to ``similarity(s_i, s_j)`` by mean squared error.

    The world model is frozen: the rows hold precomputed latents (for example from
    [`labelled_latents`][]). Both rows of a pair are drawn independently at every step,
    uniformly or in proportion to ``row_weights``.

    With ``config.occupancy_bandwidth`` the projector ends in
    [`OccupancyFeatures`][anysafe_trl.modules.OccupancyFeatures], whose cosines are the occupancy
    label itself, so there is nothing pairwise left to fit: the MLP regresses each row's label (its
    objects' flattened positions) by mean squared error, a per-row target that is better posed and
    far cheaper than cosines through the occupancy maps. ``similarity`` must then be that label; it
    is checked on the rows. With an ``output`` file the run is resumable
    ([`ResumableTraining`][anysafe_trl.resumable_training.ResumableTraining]): a checkpoint every
    ``checkpoint_every`` steps, tied to the rows, the weights and the similarity's name.

    Args:
        train_rows: ``"latent"`` and ``label_key`` entries.
        config: architecture and optimisation.
        output: optional checkpoint file.
        similarity: ground-truth similarity of two labels, for example
            [`dubins_position_similarity`][anysafe_trl.tasks.dubins.dubins_position_similarity].
        label_key: key of the labels ``similarity`` compares.
        row_weights: optional ``[len(train_rows)]`` non-negative sampling weights, for
            example to draw rare rows (constraint images of the runtime kind) more often.
        checkpoint_every: steps between checkpoints.
        logger: any torchrl logger for the loss.
        progress: show a tqdm bar.

    Returns:
        The trained projector, in eval mode.

    Raises:
        KeyError: the rows lack ``"latent"`` or ``label_key``.
        ValueError: ``row_weights`` has the wrong shape or is not a valid weighting; with
            ``occupancy_bandwidth``, the labels are not ``out_dim`` positions or
            ``similarity`` is not the occupancy label of that bandwidth.
    """
    require_entries(train_rows, ("latent", label_key), "train_projector")
    if row_weights is not None and (
        row_weights.shape != (train_rows.shape[0],)
        or not torch.isfinite(row_weights).all()
        or (row_weights < 0).any()
        or row_weights.sum() <= 0
    ):
        raise ValueError(
            f"train_projector: row_weights must be {train_rows.shape[0]} finite weights >= 0 "
            f"with a positive sum, got shape {tuple(row_weights.shape)}."
        )
    latents, labels = train_rows["latent"].float(), train_rows[label_key]
    run = ResumableTraining(
        output,
        CHECKPOINT_KIND,
        total_steps=config.steps,
        seed=config.seed,
        fingerprint={
            "config": _run_settings(config),
            "rows": tensor_fingerprint(latents, labels, row_weights),
            "similarity": callable_fingerprint(similarity),
        },
        fingerprint_defaults={"config": _run_settings(ProjectorTrainingConfig())},
        static={"config": asdict(config), "latent_dim": latents.shape[-1]},
        checkpoint_every=checkpoint_every,
        logger=logger,
        description="failure projector",
        progress=progress,
    )
    # Built after the run seeds torch, so that its initial weights depend on the seed alone,
    # not on what ran before in the process.
    projector = config.build(latents.shape[-1])
    if projector.head is not None:
        _check_occupancy_labels(projector.head, labels, similarity, config.out_dim)
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(projector.parameters(), lr=config.lr)
    run.resume(model=projector, optimizer=optimizer, generator=generator)
    with run:
        while not run.complete:
            first, second = _pairs(train_rows, config.batch_size, generator, row_weights)
            if projector.head is None:
                cosine = F.cosine_similarity(
                    projector(latents[first]), projector(latents[second]), dim=-1
                )
                loss = (cosine - similarity(labels[first], labels[second])).pow(2).mean()
            else:
                rows = torch.cat((first, second))
                loss = (projector.layers(latents[rows]) - labels[rows]).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            run.advance()
            if run.log_due:
                run.log({"projector/loss": loss.item()}, loss=f"{loss.item():.4f}")
    return projector.eval()


def _check_occupancy_labels(
    head: torch.nn.Module, labels: torch.Tensor, similarity: Similarity, out_dim: int
) -> None:
    """Raise unless the labels are ``out_dim`` positions whose ``similarity`` the head gives."""
    if labels.shape[-1] != out_dim:
        raise ValueError(
            f"train_projector: with occupancy_bandwidth the labels are the positions the MLP "
            f"predicts, so out_dim must be their size {labels.shape[-1]}, got {out_dim}."
        )
    sample = labels[
        torch.randperm(labels.shape[0], generator=torch.Generator().manual_seed(0))[:64]
    ]
    sample = sample.float()
    cosine = F.cosine_similarity(head(sample).unsqueeze(1), head(sample).unsqueeze(0), dim=-1)
    gap = (cosine - similarity(sample.unsqueeze(1), sample.unsqueeze(0))).abs().max().item()
    if gap > 1e-3:
        raise ValueError(
            "train_projector: similarity is not the occupancy label the projector's head "
            f"computes (largest difference {gap:.3f} on the rows); pass "
            f"object_occupancy_similarity with bandwidth={head.bandwidth}."
        )


def _run_settings(config: ProjectorTrainingConfig) -> dict:
    """The settings that decide the weights (all but the number of steps)."""
    return {k: v for k, v in asdict(config).items() if k != "steps"}


def load_projector(path: str | os.PathLike) -> FailureProjector:
    """Load a projector written by [`train_projector`][].

    Args:
        path: the checkpoint file.

    Raises:
        CheckpointError: the file is missing, truncated, of another kind, partial, or does
            not fit.
    """
    checkpoint = load_finished_checkpoint(path, CHECKPOINT_KIND)
    config = ProjectorTrainingConfig(
        **{**checkpoint["config"], "hidden": tuple(checkpoint["config"]["hidden"])}
    )
    projector = config.build(checkpoint["latent_dim"])
    load_state_strict(projector, checkpoint["state"]["model"], path)
    return projector.eval()
