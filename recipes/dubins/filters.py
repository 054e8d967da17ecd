"""The safety filters of the Dubins report (AnySafe, its ablations and the baselines).

Every variant is trained by the same :func:`~anysafe_trl.objectives.train_reach_avoid` on a
TorchRL env; they differ only in the env, the margin, the constraint bank and what the networks
are conditioned on (:class:`VariantParts`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, StepCounter, UnaryTransform

from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import CosineMargin, NearestPrototype, kmeans_prototypes
from anysafe_trl.tasks.dubins import DubinsCarEnv, DubinsCarParams
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMWorldModel

Variant = Literal[
    "anysafe",
    "latent_fix",
    "no_projector",
    "latent_fix_cont",
    "z_x_prototypes",
    "z_x_projected",
    "projected_x_projected",
    "privileged_any",
    "privileged_fix",
]

TABLE_I: tuple[Variant, ...] = (
    "privileged_fix",
    "privileged_any",
    "latent_fix",
    "latent_fix_cont",
    "no_projector",
    "anysafe",
)
TABLE_II: tuple[Variant, ...] = (
    "anysafe",
    "z_x_prototypes",
    "z_x_projected",
    "projected_x_projected",
)
PRIVILEGED: tuple[Variant, ...] = ("privileged_any", "privileged_fix")
FIXED: tuple[Variant, ...] = ("privileged_fix", "latent_fix", "latent_fix_cont")
# Variants whose failure set is the margin's sign, not a calibrated threshold.
UNCALIBRATED: tuple[Variant, ...] = ("privileged_any", "privileged_fix", "latent_fix")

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
    """Write :func:`state_features` of the env's true ``"state"`` under ``"latent"``."""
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


def variant_parts(
    variant: Variant,
    *,
    projector: nn.Module,
    constraint_latents: torch.Tensor,
    constraint_centres: torch.Tensor,
    fixed_latent: torch.Tensor,
    eps: float,
    classifier: nn.Module | None = None,
    prototypes: int = 9,
    seed: int = 0,
) -> VariantParts:
    """The parts of ``variant``.

    Args:
        variant: which filter.
        projector: the trained failure projector.
        constraint_latents: single-image latents of dataset states (the constraint bank).
        constraint_centres: the positions of those states (the privileged constraint bank).
        fixed_latent: latent of the image of the fixed constraint (single-constraint variants).
        eps: failure-disk radius (privileged margins).
        classifier: the fixed constraint's failure classifier (``latent_fix`` only).
        prototypes: k-means prototypes of the ``Z x P`` variant.
        seed: seed of k-means.
    """
    identity = nn.Identity()
    if variant in PRIVILEGED:
        fixed = variant == "privileged_fix"
        centres = torch.tensor([FIXED_CENTRE]) if fixed else constraint_centres
        return VariantParts(DiskMargin(eps), identity, None, centres)
    margin = CosineMargin(projector)
    if variant == "anysafe":
        return VariantParts(margin, identity, None, constraint_latents)
    if variant == "no_projector":
        return VariantParts(CosineMargin(identity), identity, None, constraint_latents)
    if variant == "latent_fix":
        if classifier is None:
            raise ValueError("The latent_fix variant needs its failure classifier.")
        return VariantParts(classifier, identity, None, fixed_latent[None])
    if variant == "latent_fix_cont":
        return VariantParts(margin, identity, None, fixed_latent[None])
    if variant == "z_x_prototypes":
        centres = kmeans_prototypes(constraint_latents, prototypes, seed=seed)
        return VariantParts(margin, NearestPrototype(centres), None, centres)
    if variant == "z_x_projected":
        return VariantParts(margin, projector, None, constraint_latents)
    if variant == "projected_x_projected":
        return VariantParts(margin, projector, projector, constraint_latents)
    raise ValueError(f"Unknown filter variant {variant!r}.")


def training_env(
    parts: VariantParts,
    *,
    privileged: bool,
    world_model: RSSMWorldModel | None,
    start_latents: TensorDictBase | None,
    env_params: DubinsCarParams,
    num_envs: int,
    horizon: int,
    sample: bool,
    seed: int,
) -> EnvBase:
    """The env a variant trains on: imagination in the world model, or the true car."""
    relabel = ConstraintRelabel(parts.bank, parts.margin, condition=parts.condition, seed=seed)
    if privileged:
        base: EnvBase = DubinsCarEnv(num_envs, from_pixels=False, seed=seed, **asdict(env_params))
        return TransformedEnv(base, Compose(state_features_transform(), relabel))
    base = LatentImaginationEnv(
        world_model, start_latents, num_envs=num_envs, sample=sample, seed=seed
    )
    transforms = [StepCounter(max_steps=horizon), relabel]
    if parts.latent_map is not None:
        transforms.insert(1, project_latent_transform(parts.latent_map))
    return TransformedEnv(base, Compose(*transforms))
