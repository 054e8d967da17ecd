"""Stages of the Dubins recipe; each caches its artefact in the run folder."""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from anysafe_trl.calibration import CalibrationResult, similar_pair_scores
from anysafe_trl.data import OfflineDataset, collect_dubins_dataset
from anysafe_trl.evaluation import DubinsAvoidSet
from anysafe_trl.modules import CosineMargin, load_projector, pair_correlation, train_projector
from anysafe_trl.world_models import load_world_model, train_world_model
from recipes.dubins.config import DubinsRecipeConfig


def dataset_expectations(config: DubinsRecipeConfig) -> dict:
    """The metadata a cached dataset must have to serve this configuration."""
    return {
        "env_params": asdict(config.env),
        "episodes_per_split": config.collect.episodes(),
        "seed": config.collect.seed,
        "num_envs": config.collect.num_envs,
    }


def training_device(config: DubinsRecipeConfig) -> torch.device:
    """The configured device, or CUDA when available and none is configured."""
    if config.device is not None:
        return torch.device(config.device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def collect(config: DubinsRecipeConfig) -> Path:
    """Collect the world-model dataset into ``run_dir/dataset``, or check the cached one."""
    path = config.run_dir / "dataset"
    if path.exists() and not config.redo:
        OfflineDataset.load(path, expect=dataset_expectations(config))
        print(f"[collect] reusing {path}")
        return path
    # A redo writes beside the old dataset and swaps only once the new one is complete.
    target = path.with_name(path.name + ".redo") if path.exists() else path
    shutil.rmtree(target, ignore_errors=True)
    start = time.perf_counter()
    dataset = collect_dubins_dataset(
        target,
        config.collect.episodes(),
        config.env,
        seed=config.collect.seed,
        num_envs=config.collect.num_envs,
        progress=config.progress,
    )
    if target != path:
        shutil.rmtree(path)
        target.rename(path)
    rows = {name: dataset[name].shape[0] for name in dataset.split_names}
    print(f"[collect] wrote {path} in {time.perf_counter() - start:.1f} s: rows per split {rows}")
    return path


def ground_truth(config: DubinsRecipeConfig) -> Path:
    """Solve the failure disk's avoid set into ``run_dir/ground_truth``, or reuse the cached one."""
    folder = config.run_dir / "ground_truth"
    if config.redo and folder.exists():
        shutil.rmtree(folder)
    solved = DubinsAvoidSet.cached(
        folder,
        config.ground_truth.eps,
        speed=config.env.speed,
        max_turn_rate=config.env.max_turn_rate,
        grid=config.ground_truth.grid,
        progress=config.progress,
    )
    info = solved.info
    print(
        f"[ground_truth] eps {solved.eps}: {info['iterations']} iterations, "
        f"last change {info['last_change']:.1e}, solved in {info['seconds']:.1f} s"
    )
    return folder


def world_model(config: DubinsRecipeConfig) -> Path:
    """Train the world model into ``run_dir/world_model.pt``, resuming a partial run."""
    path = config.run_dir / "world_model.pt"
    if config.redo:
        path.unlink(missing_ok=True)
    dataset = OfflineDataset.load(config.run_dir / "dataset", expect=dataset_expectations(config))
    model_config = dataclasses.replace(config.world_model.model, image_size=config.env.image_size)
    start = time.perf_counter()
    train_world_model(
        dataset,
        model_config,
        config.world_model.training,
        path,
        recording=config.run_dir / "world_model.rrd",
        device=training_device(config),
        progress=config.progress,
    )
    print(f"[world_model] {path} ready after {time.perf_counter() - start:.1f} s")
    return path


def _posterior_rows(config: DubinsRecipeConfig, *splits: str) -> list:
    """Posterior latents of each split's episodes, with the privileged state for labels."""
    model = load_world_model(config.run_dir / "world_model.pt")
    dataset = OfflineDataset.load(config.run_dir / "dataset")
    return [
        model.observe_episodes(dataset[split]).set("state", dataset[split]["state"][:])
        for split in splits
    ]


def projector(config: DubinsRecipeConfig) -> Path:
    """Train the failure projector into ``run_dir/projector.pt`` on train-split latents."""
    path = config.run_dir / "projector.pt"
    if path.exists() and not config.redo:
        print(f"[projector] reusing {path}")
        return path
    train_rows, test_rows = _posterior_rows(config, "train", "test")
    trained = train_projector(train_rows, config.projector, path, progress=config.progress)
    correlation = pair_correlation(trained, test_rows)
    print(f"[projector] wrote {path}: correlation with the label on test pairs {correlation:.3f}")
    return path


def calibrate(config: DubinsRecipeConfig) -> Path:
    """Calibrate ``delta`` on similar calibration-split pairs into ``run_dir/calibration.pt``."""
    path = config.run_dir / "calibration.pt"
    if path.exists() and not config.redo:
        print(f"[calibrate] reusing {path}")
        return path
    projector_path = config.run_dir / "projector.pt"
    margin = CosineMargin(load_projector(projector_path))
    eps, settings = config.ground_truth.eps, config.calibration
    [calibration_rows] = _posterior_rows(config, "calibration")
    scores = similar_pair_scores(calibration_rows, margin, eps=eps, num_pairs=settings.pairs)
    result = CalibrationResult.fit(
        scores, alpha=settings.alpha, eps=eps, split="calibration", projector=str(projector_path)
    )
    result.save(path)
    print(f"[calibrate] wrote {path}: delta {result.delta:.4f} (alpha {result.alpha}, eps {eps})")
    return path


STAGES: dict[str, Callable[[DubinsRecipeConfig], Path]] = {
    "collect": collect,
    "ground_truth": ground_truth,
    "world_model": world_model,
    "projector": projector,
    "calibrate": calibrate,
}


def run(config: DubinsRecipeConfig) -> dict[str, Path]:
    """Run the selected stages in pipeline order.

    Args:
        config: the recipe configuration.

    Returns:
        The artefact path of each stage that ran.
    """
    unknown = set(config.stages) - set(STAGES)
    if unknown:
        raise ValueError(f"Unknown stages {sorted(unknown)}; the stages are {list(STAGES)}.")
    return {name: stage(config) for name, stage in STAGES.items() if name in config.stages}
