"""The point-mass evaluation: the filter's value against the exact safe set on a grid."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict

from anysafe_trl.evaluation import SafetyConfusion
from anysafe_trl.pipeline import RunArtefacts, encode_rows
from anysafe_trl.tasks.point_mass import render_point_mass
from recipes.point_mass.config import PointMassRecipeConfig


@torch.no_grad()
def evaluate_grid(config: PointMassRecipeConfig, run: RunArtefacts) -> dict[str, Any]:
    """The value against the true safe set on a grid of positions, per test constraint.

    Beside the filter, its failure set alone and the guess "always safe" are scored.
    """
    model, test = run.world_model, run.dataset["test"]
    side, count = config.grid
    axis = torch.linspace(-1, 1, side)
    grid = torch.cartesian_prod(axis, axis)
    latents = model.encode_single(
        TensorDict(pixels=render_point_mass(grid, 32), batch_size=[len(grid)])
    )["latent"]
    chosen = torch.linspace(0, test.shape[0] - 1, count).long()
    constraints = encode_rows(model, test[chosen])["latent"]
    networks, margin, delta = run.networks("anysafe"), run.margin, run.threshold().delta
    totals: dict[str, SafetyConfusion] = {}
    values = []
    for centre, constraint in zip(test["state"][chosen], constraints, strict=True):
        inputs = TensorDict(latent=latents, constraint=constraint.expand(len(grid), -1))
        truth = (grid - centre).norm(dim=-1) >= config.eps
        values.append(networks.value(inputs).squeeze(-1))
        for name, safe in (
            ("filter", values[-1] > delta),
            ("failure_set", margin(latents, inputs["constraint"]).squeeze(-1) > delta),
            ("always_safe", torch.ones_like(truth)),
        ):
            confusion = SafetyConfusion.from_labels(safe, truth)
            totals[name] = confusion + totals[name] if name in totals else confusion
    summaries = {name: total.summary() for name, total in totals.items()}
    return {"delta": delta, "mean_value": torch.cat(values).mean().item(), **summaries}
