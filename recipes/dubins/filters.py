"""The safety filters of the Dubins report (AnySafe, its ablations and the baselines).

Every variant is trained by the same `train_reach_avoid` on a
TorchRL env; they differ only in the env, the margin, the constraint bank and what the networks
are conditioned on (`VariantParts`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, UnaryTransform

from anysafe_trl.modules import (
    CosineMargin,
    NearestPrototype,
    kmeans_prototypes,
    labelled_latents,
    load_failure_classifier,
    train_failure_classifier,
)
from anysafe_trl.pipeline import FilterVariant, RunArtefacts, StageRecord, imagination_env
from anysafe_trl.pipeline.cache import StageCache
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.tasks.dubins import DubinsCarEnv, render_dubins
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMWorldModel
from recipes.dubins.config import DubinsRecipeConfig


@dataclass(frozen=True)
class DubinsVariant(FilterVariant):
    """A filter of the Dubins report: a `FilterVariant` that may know one constraint only.

    Args:
        name: the variant's name (a `Variant`).
        calibrated: whether its failure set is the calibrated threshold (else the sign).
        imagined: whether it trains in imagination (else on the true car: privileged).
        latent_key: the key its networks read the state from.
        fixed: whether it is trained for the fixed centre constraint only.

    Examples:
        >>> VARIANTS["privileged_fix"].privileged, VARIANTS["privileged_fix"].fixed
        (True, True)
    """

    fixed: bool = False

    @property
    def privileged(self) -> bool:
        """Whether the variant reads the true state instead of a latent."""
        return not self.imagined


VARIANTS: dict[str, DubinsVariant] = {
    variant.name: variant
    for variant in (
        DubinsVariant("anysafe"),
        DubinsVariant("latent_fix", calibrated=False, fixed=True),
        DubinsVariant("no_projector"),
        DubinsVariant("latent_fix_cont", fixed=True),
        DubinsVariant("z_x_prototypes"),
        DubinsVariant("z_x_projected"),
        DubinsVariant("projected_x_projected", latent_key="projected_latent"),
        DubinsVariant("privileged_any", calibrated=False, imagined=False),
        DubinsVariant("privileged_fix", calibrated=False, imagined=False, fixed=True),
    )
}


# The constraint of the single-constraint variants (the paper's centre disk).
FIXED_CENTRE = (0.0, 0.0)


class DiskMargin(nn.Module):
    """Privileged margin ``|xy - c| - eps`` on Dubins state features ``(x, y, cos, sin)``.

    Args:
        eps: radius of the failure disk.
    """

    def __init__(self, eps: float) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, features: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Signed distance ``[..., 1]`` of positions to the disks around ``centre``."""
        return (features[..., :2] - centre).norm(dim=-1, keepdim=True) - self.eps


def state_features(state: torch.Tensor) -> torch.Tensor:
    """Privileged features ``(x, y, cos theta, sin theta)`` of Dubins states ``[..., 3]``."""
    return torch.cat((state[..., :2], state[..., 2:].cos(), state[..., 2:].sin()), -1)


def state_features_transform() -> UnaryTransform:
    """Write `state_features` of the env's true ``"state"`` under ``"latent"``."""
    return UnaryTransform(in_keys=["state"], out_keys=["latent"], fn=state_features)


def project_latent_transform(projector: nn.Module) -> UnaryTransform:
    """Write ``P(z)`` of ``"latent"`` under ``"projected_latent"`` (the ``Z~ x Z~`` variant)."""
    return UnaryTransform(
        in_keys=["latent"], out_keys=["projected_latent"], fn=torch.no_grad()(projector)
    )


@dataclass
class VariantParts:
    """What one filter variant is made of.

    Args:
        margin: ``(latent, constraint_latent) -> [..., 1]`` margins.
        condition: maps a constraint latent to what the networks are conditioned on.
        latent_map: maps the latent to what the networks read as the state (``None``: the
            latent itself); written under ``"projected_latent"`` when given.
        bank: constraint latents drawn during training.
    """

    margin: nn.Module
    condition: nn.Module
    latent_map: nn.Module | None
    bank: torch.Tensor

    @property
    def latent_key(self) -> str:
        """Key the networks read the state from."""
        return "latent" if self.latent_map is None else "projected_latent"

    @torch.no_grad()
    def network_inputs(self, latents: torch.Tensor, constraint_latents: torch.Tensor) -> TensorDict:
        """The networks' inputs for latents and constraint latents (broadcast batches)."""
        batch = torch.broadcast_shapes(latents.shape[:-1], constraint_latents.shape[:-1])
        latent = latents if self.latent_map is None else self.latent_map(latents)
        return TensorDict(
            {
                self.latent_key: latent.expand(*batch, -1),
                "constraint": self.condition(constraint_latents).expand(*batch, -1),
            },
            batch_size=batch,
        )


@dataclass(frozen=True)
class DubinsFilterInputs:
    """What every Dubins filter's env and evaluation share, computed once.

    Args:
        constraint_latents: single-image latents of dataset states (the constraint bank).
        constraint_centres: the positions of those states (the privileged constraint bank).
        fixed_latent: latent of the image of the fixed constraint (single-constraint variants).
        classifier: the fixed constraint's failure classifier (``latent_fix`` only).

    Examples:
        >>> inputs = DubinsFilterInputs(torch.zeros(4, 8), torch.zeros(4, 2), torch.zeros(8))
        >>> inputs.classifier is None
        True
    """

    constraint_latents: torch.Tensor
    constraint_centres: torch.Tensor
    fixed_latent: torch.Tensor
    classifier: nn.Module | None = None


def variant_parts(
    variant: DubinsVariant,
    inputs: DubinsFilterInputs,
    *,
    projector: nn.Module,
    eps: float,
    prototypes: int = 9,
    seed: int = 0,
) -> VariantParts:
    """The parts of ``variant``.

    Args:
        variant: which filter.
        inputs: the constraint bank, the fixed constraint and Latent-Fix's classifier.
        projector: the trained failure projector.
        eps: failure-disk radius (privileged margins).
        prototypes: k-means prototypes of the ``Z x P`` variant.
        seed: seed of k-means.
    """
    constraint_latents, fixed_latent = inputs.constraint_latents, inputs.fixed_latent
    identity = nn.Identity()
    if variant.privileged:
        centres = torch.tensor([FIXED_CENTRE]) if variant.fixed else inputs.constraint_centres
        return VariantParts(DiskMargin(eps), identity, None, centres)
    margin = CosineMargin(projector)
    name = variant.name
    if name == "anysafe":
        return VariantParts(margin, identity, None, constraint_latents)
    if name == "no_projector":
        return VariantParts(CosineMargin(identity), identity, None, constraint_latents)
    if name == "latent_fix":
        if inputs.classifier is None:
            raise ValueError("The latent_fix variant needs its failure classifier.")
        return VariantParts(inputs.classifier, identity, None, fixed_latent[None])
    if name == "latent_fix_cont":
        return VariantParts(margin, identity, None, fixed_latent[None])
    if name == "z_x_prototypes":
        centres = kmeans_prototypes(constraint_latents, prototypes, seed=seed)
        return VariantParts(margin, NearestPrototype(centres), None, centres)
    if name == "z_x_projected":
        return VariantParts(margin, projector, None, constraint_latents)
    if name == "projected_x_projected":
        return VariantParts(margin, projector, projector, constraint_latents)
    raise ValueError(f"Unknown filter variant {name!r}.")


def training_env(
    config: DubinsRecipeConfig,
    parts: VariantParts,
    *,
    privileged: bool,
    world_model: RSSMWorldModel,
    start_latents: TensorDictBase | None,
) -> EnvBase:
    """The env a variant trains on: imagination in the world model, or the true car."""
    seed = config.filter.training.seed
    relabel = ConstraintRelabel(parts.bank, parts.margin, condition=parts.condition, seed=seed)
    if privileged:
        num_envs = config.filter.imagined_envs
        base = DubinsCarEnv(num_envs, from_pixels=False, seed=seed, **asdict(config.env))
        return TransformedEnv(base, Compose(state_features_transform(), relabel))
    between = [] if parts.latent_map is None else [project_latent_transform(parts.latent_map)]
    sample = config.filter.sample
    return imagination_env(
        world_model, start_latents, relabel, config.filter, sample=sample, between=between
    )


@torch.no_grad()
def encode_states(
    model: RSSMWorldModel, states: torch.Tensor, config: DubinsRecipeConfig
) -> torch.Tensor:
    """Single-image latents of Dubins states ``[N, 3]``, rendered as the env renders them."""
    pieces = []
    for chunk in states.split(2048):
        observation = TensorDict(
            pixels=render_dubins(chunk, config.env.image_size, config.env.half_width),
            proprio=torch.stack((chunk[:, 2].cos(), chunk[:, 2].sin()), -1),
            batch_size=[len(chunk)],
        )
        pieces.append(model.encode_single(observation)["latent"])
    return torch.cat(pieces)


def filter_parts(
    config: DubinsRecipeConfig, run: RunArtefacts, variants: Sequence[str] = ()
) -> DubinsFilterInputs:
    """Constraint bank and fixed constraint shared by every variant (seeded, reproducible).

    With ``latent_fix`` among ``variants``, Latent-Fix's classifier too.
    """
    model, settings = run.world_model, config.filter
    generator = torch.Generator().manual_seed(config.filter.training.seed)
    train = run.dataset["train"]
    positions = train["state"][:, :2]
    inside = (positions.abs() <= settings.constraint_half_width).all(-1).nonzero().squeeze(-1)
    chosen = inside[torch.randperm(len(inside), generator=generator)[: settings.constraint_bank]]
    chosen = chosen.sort().values
    fixed_state = torch.tensor([[*FIXED_CENTRE, 0.0]])
    classifier = None
    if "latent_fix" in variants:
        path = run.own(CLASSIFIER)
        if not path.exists():
            raise FileNotFoundError(
                f"{path} is missing: run the latent_fix_classifier stage first "
                "(--stages latent_fix_classifier filter ...)."
            )
        classifier = load_failure_classifier(path)
    return DubinsFilterInputs(
        constraint_latents=encode_rows(model, train[chosen])["latent"],
        constraint_centres=positions[chosen],
        fixed_latent=encode_states(model, fixed_state, config)[0],
        classifier=classifier,
    )


CLASSIFIER = "latent_fix_classifier.pt"


def classifier_settings(config: DubinsRecipeConfig) -> float:
    """What Latent-Fix's classifier is made from, beside the world model and the dataset."""
    return config.ground_truth.eps


def classifier_artefacts(config: DubinsRecipeConfig, run: RunArtefacts) -> tuple[Path, ...]:
    """Latent-Fix's classifier, where the run trains Latent-Fix."""
    return (run.own(CLASSIFIER),) if "latent_fix" in config.filter.selected() else ()


def latent_fix_classifier(
    config: DubinsRecipeConfig, run: RunArtefacts, record: StageRecord
) -> Path:
    """Train Latent-Fix's failure classifier for the fixed centre disk, or reuse it.

    A run without Latent-Fix makes nothing, and returns the path it would write.
    """
    path = run.own(CLASSIFIER)
    cache = StageCache("latent_fix_classifier", record, redo=config.redo)
    if not record.artefacts or cache.reusable():
        return path
    rows = labelled_latents(run.world_model, run.dataset["train"], label_key="state")
    centre = torch.tensor(FIXED_CENTRE)
    rows["failure"] = (rows["state"][:, :2] - centre).norm(dim=-1) < config.ground_truth.eps
    with cache.remaking():
        train_failure_classifier(rows, path, progress=config.progress)
    return path


def build_variant(
    config: DubinsRecipeConfig,
    variant: DubinsVariant,
    inputs: DubinsFilterInputs,
    projector: nn.Module,
) -> VariantParts:
    """The parts of one variant from the run's projector and the shared inputs."""
    parts = variant_parts(
        variant,
        inputs,
        projector=projector,
        eps=config.ground_truth.eps,
        seed=config.filter.training.seed,
    )
    if parts.latent_key != variant.latent_key:
        raise ValueError(
            f"Variant {variant.name!r} trains on {variant.latent_key!r} but its parts write "
            f"{parts.latent_key!r}."
        )
    return parts
