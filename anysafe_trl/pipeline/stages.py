"""The stages every recipe runs; each asks the recipe's `Task` for what differs.

Each stage caches its artefact in the run folder and records what it was made from
(`anysafe_trl.pipeline.provenance`), so a later run reuses what is current and remakes what is
not. `Recipe` binds them to a task, in pipeline order.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, StepCounter, Transform, TransformedEnv

from anysafe_trl._io import atomic_path, staging_prefix
from anysafe_trl.calibration import CalibrationResult
from anysafe_trl.data import OfflineDataset
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import (
    CosineMargin,
    labelled_latents,
    load_projector,
    pair_correlation,
    train_projector,
)
from anysafe_trl.objectives import train_reach_avoid
from anysafe_trl.pipeline.config import FilterStage
from anysafe_trl.pipeline.provenance import ArtefactChanged, digest, is_current, record_inputs
from anysafe_trl.pipeline.runs import (
    collect_dataset,
    encode_rows,
    load_metrics,
    remove_stale,
    replacing,
    reuse_artefact,
    run_in_processes,
    run_stages,
    training_device,
    unfinished_filters,
)
from anysafe_trl.pipeline.task import FilterVariant, Task
from anysafe_trl.recording import RerunLogger
from anysafe_trl.world_models import RSSMWorldModel, load_world_model, train_world_model

Stage = Callable[[Any], Path]


def _path(config: Any, name: str) -> Path:
    return Path(config.run_dir) / name


def load_dataset(task: Task, config: Any) -> OfflineDataset:
    """The run's dataset, checked against what ``config`` expects of it."""
    return OfflineDataset.load(_path(config, "dataset"), expect=task.dataset_expectations(config))


def collect(task: Task, config: Any) -> Path:
    """Collect the world-model dataset into ``run_dir/dataset``, or check the cached one."""
    write = functools.partial(task.collect, config)
    expect = task.dataset_expectations(config)
    return collect_dataset(_path(config, "dataset"), write, expect, redo=config.redo)


def world_model_settings(task: Task, config: Any) -> dict:
    """What the world model is made from, beside the dataset (which sets its other sizes)."""
    return {
        "model": asdict(task.world_model_config(config, None)),
        "training": asdict(config.world_model.training),
    }


@dataclass(frozen=True)
class StageRecord:
    """What one cached stage makes, from which artefacts, with which settings.

    Args:
        artefacts: the files the stage writes, each with its record of inputs beside it.
        inputs: the run-folder artefacts the stage reads.
        settings: the settings it records (a stale record remakes the artefacts).
    """

    artefacts: tuple[Path, ...]
    inputs: tuple[Path, ...]
    settings: Any


def stage_records(task: Task, config: Any) -> dict[str, StageRecord]:
    """The record of every stage that caches its artefacts, in pipeline order.

    The one place that says what each stage reads: the stages record it, and a run checks
    before any work that no stage it runs would read a stale artefact
    ([`Recipe.check_inputs`][anysafe_trl.pipeline.stages.Recipe.check_inputs]).
    """
    settings = task.settings(config)
    dataset = (_path(config, "dataset"), *(_path(config, name) for name in task.extra_inputs))
    model, projector = _path(config, "world_model.pt"), _path(config, "projector.pt")
    calibration = tuple(_path(config, file.name) for file in task.calibration_files(config))
    filters = tuple(filter_path(config, variant) for variant in task.filter_variants(config))
    return {
        "world_model": StageRecord((model,), dataset[:1], world_model_settings(task, config)),
        "projector": StageRecord((projector,), (model, *dataset), settings["projector"]),
        "calibrate": StageRecord(calibration, (projector, model, *dataset), settings["calibrate"]),
        "filter": StageRecord(filters, (model, projector, *dataset), settings["filter"]),
        "evaluate": StageRecord(
            (_path(config, "metrics.json"),),
            (*dataset, model, projector, *calibration, *filters),
            settings["evaluate"],
        ),
    }


def world_model(task: Task, config: Any) -> Path:
    """Train the world model into ``run_dir/world_model.pt``, resuming a partial run."""
    record = stage_records(task, config)["world_model"]
    (path,), inputs, settings = record.artefacts, record.inputs, record.settings
    dataset = load_dataset(task, config)
    start = time.perf_counter()
    with replacing("world_model", [path], inputs, settings, redo=config.redo):
        train_world_model(
            dataset,
            task.world_model_config(config, dataset),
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


def load_run_world_model(config: Any) -> RSSMWorldModel:
    """The run's trained world model."""
    return load_world_model(_path(config, "world_model.pt"))


def load_run_margin(config: Any) -> CosineMargin:
    """The cosine margin of the run's trained projector."""
    return CosineMargin(load_projector(_path(config, "projector.pt")))


def labelled_split(
    task: Task, config: Any, split: str, *, label_key: str, model: RSSMWorldModel | None = None
) -> TensorDict:
    """Posterior and single-image latents of a dataset split, with its ``label_key`` entry.

    ``model`` is the run's world model, loaded if not given.
    """
    model = model if model is not None else load_run_world_model(config)
    return labelled_latents(model, load_dataset(task, config)[split], label_key=label_key)


def bank_rows(config: Any, rows: int) -> torch.Tensor:
    """Indices of ``filter.constraint_bank`` of ``rows`` rows, drawn with the filter's seed.

    The indices come sorted, so the bank keeps the dataset's order.
    """
    generator = torch.Generator().manual_seed(config.filter.training.seed)
    chosen = torch.randperm(rows, generator=generator)
    return chosen[: config.filter.constraint_bank].sort().values


def projector(task: Task, config: Any) -> Path:
    """Train the failure projector into ``run_dir/projector.pt`` on the task's rows."""
    record = stage_records(task, config)["projector"]
    (path,), inputs, settings = record.artefacts, record.inputs, record.settings
    if reuse_artefact("projector", path, inputs, settings, redo=config.redo):
        return path
    job = task.projector_job(config, load_run_world_model(config))
    labels = {"similarity": job.similarity, "label_key": job.label_key}
    with replacing("projector", [path], inputs, settings, redo=config.redo, resumable=False):
        trained = train_projector(
            job.rows,
            job.training,
            path,
            row_weights=job.row_weights,
            progress=config.progress,
            **labels,
        )
    record_inputs(path, inputs, settings)
    single = job.test_rows["single_image"]
    posterior = pair_correlation(trained, job.test_rows[~single], **labels)
    print(
        f"[projector] wrote {path}: correlation with the label on test pairs "
        f"{posterior:.3f} (posterior latents), "
        f"{pair_correlation(trained, job.test_rows[single], **labels):.3f} (single images)"
    )
    return path


def calibrate(task: Task, config: Any) -> Path:
    """Calibrate each of the task's thresholds on its pair scores; returns the first one."""
    files = task.calibration_files(config)
    record = stage_records(task, config)["calibrate"]
    paths, inputs, settings = record.artefacts, record.inputs, record.settings
    remove_stale("calibrate", Path(config.run_dir), "calibration*.pt", paths)
    if all(reuse_artefact("calibrate", path, inputs, settings, redo=config.redo) for path in paths):
        return paths[0]
    # The projector by its contents, not its path, so that a copied run folder stays current.
    projector = f"sha256:{digest(_path(config, 'projector.pt'))}"
    scores = task.calibration_scores(config, load_run_margin(config), load_run_world_model(config))
    for file, path in zip(files, paths, strict=True):
        result = CalibrationResult.fit(
            scores[file.eps],
            alpha=file.alpha,
            eps=file.eps,
            split="calibration",
            projector=projector,
        )
        result.save(path)
        record_inputs(path, inputs, settings)
        print(
            f"[calibrate] wrote {path}: delta {result.delta:.4f} (alpha {file.alpha}, "
            f"eps {file.eps}, {result.num_scores} pairs)"
        )
    return paths[0]


def filter_path(config: Any, variant: FilterVariant) -> Path:
    """Checkpoint of one filter."""
    return _path(config, "filters") / f"{variant.name}.pt"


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


def _train_filter(task: Task, config: Any, inputs_path: Path, variant: FilterVariant) -> None:
    """Train one filter from the shared inputs that `train_filters` saved."""
    shared = torch.load(inputs_path, weights_only=False)
    model = load_run_world_model(config)
    starts = shared["start_latents"] if variant.imagined else None
    env = task.filter_env(config, variant, shared["task"], model, starts)
    start = time.perf_counter()
    train_reach_avoid(
        env,
        config.filter.training,
        filter_path(config, variant),
        latent_key=variant.latent_key,
        logger=RerunLogger(
            variant.name, _path(config, "filters"), application_id="anysafe_trl_reach_avoid"
        ),
        unsafe_threshold=shared["delta"] if variant.calibrated else 0.0,
        metadata={"filter": variant.name},
        progress=config.progress,
    )
    print(f"[filter] {variant.name} trained in {time.perf_counter() - start:.1f} s", flush=True)


def train_filters(task: Task, config: Any) -> Path:
    """Train each of the task's filters into ``run_dir/filters/<name>.pt``.

    The filters train ``filter.workers`` at a time, each in its own process of one torch
    thread (with one worker or one filter to train, here, in order, on this process's
    threads: the thread count changes the last bits of a training). The threshold is applied
    after training (it is only logged during it), so a filter depends on the projector but not
    on the calibration.
    """
    folder = _path(config, "filters")
    record = stage_records(task, config)["filter"]
    variants = task.filter_variants(config)
    paths = {variant.name: filter_path(config, variant) for variant in variants}
    with replacing("filter", record.artefacts, record.inputs, record.settings, redo=config.redo):
        todo = set(unfinished_filters(paths))
        todo = [variant for variant in variants if variant.name in todo]
        if todo:
            _train_variants(task, config, todo, folder)
    return folder


def _train_variants(task: Task, config: Any, todo: list[FilterVariant], folder: Path) -> None:
    """Train the filters ``todo`` into ``folder``, ``filter.workers`` at a time."""
    folder.mkdir(parents=True, exist_ok=True)
    model = load_run_world_model(config)
    dataset = load_dataset(task, config)
    shared = {"task": task.filter_inputs(config, model, dataset, todo), "start_latents": None}
    if any(variant.imagined for variant in todo):
        shared["start_latents"] = start_latents(model, dataset["train"], config.filter)
    shared["delta"] = None
    if any(variant.calibrated for variant in todo):
        threshold = _path(config, task.calibration_files(config)[0].name)
        shared["delta"] = CalibrationResult.load(threshold).delta
    # Named as a staging file, so that an interrupted run's copy is removed at the next start.
    handle, shared_path = tempfile.mkstemp(prefix=staging_prefix("filter-inputs"), dir=folder)
    os.close(handle)
    try:
        torch.save(shared, shared_path)
        train = functools.partial(_train_filter, task, config, Path(shared_path))
        run_in_processes(train, todo, config.filter.workers)
    finally:
        Path(shared_path).unlink(missing_ok=True)


def evaluate(task: Task, config: Any) -> Path:
    """Evaluate the trained filters into ``run_dir/metrics.json`` (the task's protocol)."""
    record = stage_records(task, config)["evaluate"]
    (path,), inputs, settings = record.artefacts, record.inputs, record.settings
    if reuse_artefact("evaluate", path, inputs, settings, redo=config.redo):
        return path
    start = time.perf_counter()
    metrics = task.evaluate(config)
    metrics["seconds"] = time.perf_counter() - start
    with atomic_path(path) as staging:
        staging.write_text(json.dumps(metrics, indent=2))
    record_inputs(path, inputs, settings)
    print(f"[evaluate] wrote {path} in {metrics['seconds']:.1f} s")
    return path


def report(task: Task, config: Any) -> Path:
    """Write ``run_dir/report.md`` and ``run_dir/config.json`` from ``metrics.json``.

    The report is the task's sections, then the configuration.
    """
    metrics = load_metrics(config.run_dir)
    config_text = json.dumps(asdict(config), indent=2, default=str)
    _path(config, "config.json").write_text(config_text)
    path = _path(config, "report.md")
    lines = [*task.report(config, metrics), "", "## Configuration", "", "```json", config_text]
    path.write_text("\n".join([*lines, "```", ""]))
    print(f"[report] wrote {path}")
    return path


class Recipe:
    """A task's pipeline: the shared stages bound to it, with the task's own after collect.

    Args:
        task: the recipe's task.
        own: stages of the task's own (a ground truth, constraint scenes), each taking the
            configuration, run after collect in the given order.

    Examples:
        >>> def ground_truth(config):  # a task's own stage, returning its artefact's path
        ...     return config.run_dir / "ground_truth.pt"
        >>> recipe = Recipe(task=None, own={"ground_truth": ground_truth})
        >>> list(recipe.stages)  # doctest: +NORMALIZE_WHITESPACE
        ['collect', 'ground_truth', 'world_model', 'projector', 'calibrate', 'filter',
         'evaluate', 'report']
    """

    def __init__(self, task: Task, own: Mapping[str, Stage] | None = None) -> None:
        self.task = task
        shared = (
            ("world_model", world_model),
            ("projector", projector),
            ("calibrate", calibrate),
            ("filter", train_filters),
            ("evaluate", evaluate),
            ("report", report),
        )
        self.stages: dict[str, Stage] = {
            "collect": functools.partial(collect, task),
            **(own or {}),
            **{name: functools.partial(stage, task) for name, stage in shared},
        }

    def settings(self, config: Any) -> dict[str, Any]:
        """What each cached artefact records it is made from (its settings; inputs aside)."""
        return {
            "collect": self.task.dataset_expectations(config),
            "world_model": world_model_settings(self.task, config),
            **self.task.settings(config),
        }

    def check_inputs(self, config: Any) -> None:
        """Refuse a run whose stages would read an artefact that is stale for ``config``.

        Walking the pipeline in order, an artefact is stale when its record differs from what
        ``config`` makes it from, or when it reads an artefact that is stale or that a stage
        of this run remakes. A stage of this run may remake a stale artefact of its own, but
        not read one that another stage, left out of ``--stages``, would have to remake; the
        report reads the metrics.

        Raises:
            ArtefactChanged: a stage would read a stale artefact; the message names it and
                the stage that remakes it.
        """
        changing: set[Path] = set()  # remade by this run
        stale: dict[Path, str] = {}  # stale, left out of this run: the first stage to remake
        records = stage_records(self.task, config)
        reads = {name: record.inputs for name, record in records.items()}
        reads["report"] = records["evaluate"].artefacts
        for name in self.stages:
            if name in config.stages:
                for path in reads.get(name, ()):
                    if path in stale:
                        raise ArtefactChanged(
                            f"the {name} stage would read {path}, which is missing or stale for "
                            f"these settings; add {stale[path]} and the stages after it to "
                            "--stages (or leave --stages out)."
                        )
            record = records.get(name)
            if record is None:
                continue
            upstream = [stale[path] for path in record.inputs if path in stale]
            current = not (config.redo and name in config.stages) and all(
                is_current(path, record.inputs, record.settings) for path in record.artefacts
            )
            if current and not upstream and not changing.intersection(record.inputs):
                continue
            for path in record.artefacts:
                if name in config.stages:
                    changing.add(path)
                else:
                    stale[path] = upstream[0] if upstream else name

    def run(self, config: Any) -> dict[str, Path]:
        """Run the stages in ``config.stages``, in pipeline order; returns their artefacts.

        Before any stage, [`check_inputs`][anysafe_trl.pipeline.stages.Recipe.check_inputs] refuses
        a run that would read a stale artefact.
        """
        return run_stages(self.stages, config, check=self.check_inputs)
