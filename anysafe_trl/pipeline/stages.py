"""The stages every recipe runs; each asks the recipe's `Task` for what differs.

Each stage function takes the task, the configuration, the run's `RunArtefacts` and its
`StageRecord` (`anysafe_trl.pipeline.graph`), and caches its artefacts in the run folder with
that record (`anysafe_trl.pipeline.provenance`), so a later run reuses what is current and
remakes what is not. `anysafe_trl.pipeline.Recipe` declares them and binds them to a task.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, StepCounter, Transform, TransformedEnv

from anysafe_trl._io import atomic_path, staging_prefix
from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import pair_correlation, train_projector
from anysafe_trl.objectives import load_safety_networks, train_reach_avoid
from anysafe_trl.pipeline.artefacts import RunArtefacts
from anysafe_trl.pipeline.cache import StageCache
from anysafe_trl.pipeline.config import FilterStage
from anysafe_trl.pipeline.graph import StageRecord
from anysafe_trl.pipeline.provenance import digest
from anysafe_trl.pipeline.runs import (
    collect_dataset,
    encode_rows,
    load_metrics,
    run_in_processes,
    training_device,
)
from anysafe_trl.pipeline.task import FilterVariant, PipelineConfig, Task
from anysafe_trl.recording import RerunLogger
from anysafe_trl.world_models import RSSMWorldModel, train_world_model

AnyTask = Task[Any, Any, Any]


def world_model_settings(task: AnyTask, config: PipelineConfig) -> dict:
    """What the world model is made from, beside the dataset."""
    return {
        "model": asdict(task.settings(config).world_model),
        "training": asdict(config.world_model.training),
    }


def collect(task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord) -> Path:
    """Collect the world-model dataset into the run folder, or check the cached one."""
    write = functools.partial(task.collect, config)
    return collect_dataset(run.dataset_path, write, run.dataset_expectations, redo=config.redo)


def world_model(
    task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord
) -> Path:
    """Train the world model into ``world_model.pt``, resuming a partial run."""
    (path,) = record.artefacts
    start = time.perf_counter()
    with StageCache("world_model", record, redo=config.redo).remaking(resumable=True):
        train_world_model(
            run.dataset,
            task.settings(config).world_model,
            config.world_model.training,
            path,
            logger=RerunLogger(
                "world_model", config.run_dir, application_id="anysafe_trl_world_model"
            ),
            device=training_device(config.device),
            progress=config.progress,
        )
    print(f"[world_model] {path} ready after {time.perf_counter() - start:.1f} s")
    return path


def bank_rows(stage: FilterStage, rows: int) -> torch.Tensor:
    """Indices of ``stage.constraint_bank`` of ``rows`` rows, drawn with the filter's seed.

    The indices come sorted, so the bank keeps the dataset's order.
    """
    generator = torch.Generator().manual_seed(stage.training.seed)
    chosen = torch.randperm(rows, generator=generator)
    return chosen[: stage.constraint_bank].sort().values


def projector(
    task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord
) -> Path:
    """Train the failure projector into ``projector.pt`` on the task's rows."""
    (path,) = record.artefacts
    cache = StageCache("projector", record, redo=config.redo)
    if cache.reusable():
        return path
    job = task.projector_job(config, run)
    with cache.remaking():
        trained = train_projector(
            job.rows,
            job.training,
            path,
            similarity=job.similarity,
            label_key=job.label_key,
            row_weights=job.row_weights,
            progress=config.progress,
        )
    single = job.test_rows["single_image"]
    correlations = [
        pair_correlation(trained, rows, similarity=job.similarity, label_key=job.label_key)
        for rows in (job.test_rows[~single], job.test_rows[single])
    ]
    print(
        f"[projector] wrote {path}: correlation with the label on test pairs "
        f"{correlations[0]:.3f} (posterior latents), {correlations[1]:.3f} (single images)"
    )
    return path


def calibrate(
    task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord
) -> Path:
    """Calibrate each of the task's thresholds on its pair scores; returns the first one."""
    paths, cache = record.artefacts, StageCache("calibrate", record, redo=config.redo)
    cache.remove_others(run.run_dir, "calibration*.pt")
    if cache.reusable():
        return paths[0]
    # The projector by its contents, not its path, so that a copied run folder stays current.
    projector = f"sha256:{digest(run.projector_path)}"
    scores = task.calibration_scores(config, run)
    with cache.remaking():
        for file, path in zip(run.calibrations, paths, strict=True):
            result = CalibrationResult.fit(
                scores[file.eps],
                alpha=file.alpha,
                eps=file.eps,
                split="calibration",
                projector=projector,
            )
            result.save(path)
            print(
                f"[calibrate] wrote {path}: delta {result.delta:.4f} (alpha {file.alpha}, "
                f"eps {file.eps}, {result.num_scores} pairs)"
            )
    return paths[0]


def start_latents(model: RSSMWorldModel, train: TensorDictBase, stage: FilterStage) -> TensorDict:
    """The imagination's start latents, seeded by ``stage.training.seed``.

    Args:
        model: the world model that encodes them.
        train: the training split's rows (``"pixels"``, ``"proprio"`` where the model reads it,
            and the episode layout `RSSMWorldModel.observe_episodes` reads).
        stage: the filter stage's settings (``single_image_starts``, ``training.seed``).

    Returns:
        ``"state"`` and ``"belief"`` of every training episode's posteriors, then of
        ``stage.single_image_starts`` single training images.
    """
    generator = torch.Generator().manual_seed(stage.training.seed + 1)
    single = torch.randperm(train.shape[0], generator=generator)
    single = single[: stage.single_image_starts].sort().values
    return torch.cat(
        (
            model.observe_episodes(train).select("state", "belief"),
            encode_rows(model, train[single]).select("state", "belief"),
        )
    )


def imagination_env(
    model: RSSMWorldModel,
    start_latents: TensorDictBase,
    relabel: Transform,
    stage: FilterStage,
    *,
    sample: bool,
    between: Sequence[Transform] = (),
) -> TransformedEnv:
    """A filter's training env: ``stage.horizon`` imagined steps from the start latents.

    Args:
        model: the world model that imagines.
        start_latents: the `start_latents`.
        relabel: the `ConstraintRelabel` that draws the constraints and writes the margins.
        stage: the filter stage's settings (``imagined_envs``, ``horizon``, ``training.seed``).
        sample: sample the stochastic states in imagination (else follow the prior means).
        between: transforms between the step counter and ``relabel``.
    """
    seed = stage.training.seed
    base = LatentImaginationEnv(
        model, start_latents, num_envs=stage.imagined_envs, sample=sample, seed=seed
    )
    steps = StepCounter(max_steps=stage.horizon)
    return TransformedEnv(base, Compose(steps, *between, relabel))


def _train_filter(
    task: AnyTask,
    config: PipelineConfig,
    run: RunArtefacts,
    inputs_path: Path,
    variant: FilterVariant,
) -> None:
    """Train one filter from the shared inputs that `train_filters` saved."""
    shared = torch.load(inputs_path, weights_only=False)
    starts = shared["start_latents"] if variant.imagined else None
    env = task.filter_env(config, variant, shared["task"], run, starts)
    start = time.perf_counter()
    train_reach_avoid(
        env,
        config.filter.training,
        run.filter_path(variant),
        latent_key=variant.latent_key,
        logger=RerunLogger(
            variant.name, run.filters_path, application_id="anysafe_trl_reach_avoid"
        ),
        unsafe_threshold=shared["delta"] if variant.calibrated else 0.0,
        metadata={"filter": variant.name},
        progress=config.progress,
    )
    print(f"[filter] {variant.name} trained in {time.perf_counter() - start:.1f} s", flush=True)


def train_filters(
    task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord
) -> Path:
    """Train each of the task's filters into ``filters/<name>.pt``.

    The filters train ``filter.workers`` at a time, each in its own process of one torch
    thread (with one worker or one filter to train, here, in order, on this process's
    threads: the thread count changes the last bits of a training). The threshold is applied
    after training (it is only logged during it), so a filter depends on the projector but not
    on the calibration.
    """
    cache = StageCache("filter", record, redo=config.redo)
    with cache.remaking(resumable=True):
        unfinished = set(cache.unfinished(load_safety_networks))
        todo = [v for v in task.filter_variants(config) if run.filter_path(v) in unfinished]
        if todo:
            _train_variants(task, config, run, todo)
    return run.filters_path


def _train_variants(
    task: AnyTask, config: PipelineConfig, run: RunArtefacts, todo: list[FilterVariant]
) -> None:
    """Train the filters ``todo``, ``filter.workers`` at a time."""
    folder = run.filters_path
    folder.mkdir(parents=True, exist_ok=True)
    shared: dict[str, Any] = {"task": task.filter_inputs(config, run, todo), "start_latents": None}
    if any(variant.imagined for variant in todo):
        shared["start_latents"] = start_latents(
            run.world_model, run.dataset["train"], config.filter
        )
    shared["delta"] = None
    if any(variant.calibrated for variant in todo):
        shared["delta"] = run.threshold().delta
    # Named as a staging file, so that an interrupted run's copy is removed at the next start.
    handle, shared_path = tempfile.mkstemp(prefix=staging_prefix("filter-inputs"), dir=folder)
    os.close(handle)
    try:
        torch.save(shared, shared_path)
        train = functools.partial(_train_filter, task, config, run.reopened(), Path(shared_path))
        run_in_processes(train, todo, config.filter.workers)
    finally:
        Path(shared_path).unlink(missing_ok=True)


def evaluate(task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord) -> Path:
    """Evaluate the trained filters into ``metrics.json`` (the task's protocol)."""
    (path,) = record.artefacts
    cache = StageCache("evaluate", record, redo=config.redo)
    if cache.reusable():
        return path
    start = time.perf_counter()
    metrics = task.evaluate(config, run)
    metrics["seconds"] = time.perf_counter() - start
    with cache.remaking(), atomic_path(path) as staging:
        staging.write_text(json.dumps(metrics, indent=2))
    print(f"[evaluate] wrote {path} in {metrics['seconds']:.1f} s")
    return path


def report(task: AnyTask, config: PipelineConfig, run: RunArtefacts, record: StageRecord) -> Path:
    """Write ``report.md`` and ``config.json`` from ``metrics.json``.

    The report is the task's sections, then the configuration.
    """
    metrics = load_metrics(config.run_dir)
    config_text = json.dumps(asdict(config), indent=2, default=str)  # type: ignore[call-overload]
    run.output("config.json").write_text(config_text)
    path = run.output("report.md")
    lines = [*task.report(config, metrics, run), "", "## Configuration", "", "```json", config_text]
    path.write_text("\n".join([*lines, "```", ""]))
    print(f"[report] wrote {path}")
    return path
