"""Are the Franka sweep's runtime constraint images like anything the filter was trained on?

Run from the repository root after the recipe's projector stage:
``python -m benchmarks.franka_constraint_latents --run-dir runs/franka-sweep-quick``.

The runtime constraint images (every box packed into a 14 cm region) are compared with the
world-model data in three ways, each for held-out test frames as the reference:

- *arrangement*: the highest label ``object_occupancy_similarity`` between an image's boxes and
  those of any training image (1: the training data hold the same arrangement);
- *latent*: the distance of the image's single-image latent to its nearest training latent;
- *projected*: the same after the failure projector, on unit vectors.

Each is measured against the world-model training images alone and against the rendered
constraint scenes of the train split, which the recipe adds to the projector's rows and the
constraint bank. Medians over the images are printed.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch
import torch.nn.functional as F

from anysafe_trl.data import OfflineDataset
from anysafe_trl.modules import load_projector, object_occupancy_similarity
from anysafe_trl.pipeline.runs import encode_rows
from anysafe_trl.tasks.franka_sweep import render_constraint_scenes
from anysafe_trl.world_models import load_world_model
from recipes.franka_sweep.config import PRESETS


def nearest(queries: torch.Tensor, references: torch.Tensor) -> torch.Tensor:
    """Distance of each query to its nearest reference row."""
    chunks = queries.split(512)
    return torch.cat([torch.cdist(chunk, references).min(-1).values for chunk in chunks])


def best_label(queries: torch.Tensor, references: torch.Tensor, bandwidth: float) -> torch.Tensor:
    """Highest occupancy similarity of each query's arrangement to a reference arrangement."""
    return torch.stack(
        [
            object_occupancy_similarity(query, references, bandwidth=bandwidth).max()
            for query in queries
        ]
    )


def main() -> None:
    """Print the medians of the three measures for test frames and runtime constraint images."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run-dir", type=Path, default=Path("runs/franka-sweep-quick"))
    parser.add_argument("--images", type=int, default=300, help="test frames and constraints")
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS["quick"][1], run_dir=args.run_dir)
    model = load_world_model(args.run_dir / "world_model.pt")
    projector = load_projector(args.run_dir / "projector.pt")
    dataset = OfflineDataset.load(args.run_dir / "dataset")
    scenes = OfflineDataset.load(args.run_dir / "constraint_scenes")["train"]
    size, bandwidth = config.env.image_size, config.labels.bandwidth
    generator = torch.Generator().manual_seed(0)
    test = dataset["test"]
    test = test[torch.randperm(test.shape[0], generator=generator)[: args.images]]
    # Runtime-kind constraints with a seed of their own (the evaluation draws its own too).
    runtime = render_constraint_scenes(
        args.images, config.env, region_size=config.evaluation.region_size, seed=12345
    )
    references = {"training images": dataset["train"], "constraint scenes": scenes}
    queries = {"test frames": test, "runtime constraints": runtime}

    def described(rows) -> dict[str, torch.Tensor]:
        latent = encode_rows(model, rows)["latent"]
        with torch.no_grad():
            projected = F.normalize(projector(latent), dim=-1)
        return {
            "latent": latent,
            "projected": projected,
            "state": rows["object_pixels"][:].flatten(-2) / size,
        }

    references = {name: described(rows) for name, rows in references.items()}
    queries = {name: described(rows) for name, rows in queries.items()}
    print(f"medians over {args.images} images each ({args.run_dir})")
    print(f"{'images':<20} {'against':<18} {'arrangement':>12} {'latent':>8} {'projected':>10}")
    for query_name, query in queries.items():
        for reference_name, reference in references.items():
            label = best_label(query["state"], reference["state"], bandwidth).median()
            latent = nearest(query["latent"], reference["latent"]).median()
            projected = nearest(query["projected"], reference["projected"]).median()
            print(
                f"{query_name:<20} {reference_name:<18} {label:>12.3f} {latent:>8.2f} "
                f"{projected:>10.3f}"
            )


if __name__ == "__main__":
    main()
