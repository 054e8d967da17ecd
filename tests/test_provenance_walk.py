"""Every recipe setting remakes exactly the cached stages that depend on it, and no others."""

import dataclasses
import typing
from pathlib import Path

import pytest

from anysafe_trl.pipeline.provenance import BOOKKEEPING, normalise
from recipes import dubins, franka_sweep, point_mass
from recipes.dubins.pipeline import RECIPE as DUBINS
from recipes.franka_sweep.pipeline import RECIPE as FRANKA

# The stages that read a setting themselves, by the longest matching field path; what reads
# their artefacts is remade too. Bookkeeping fields and run options remake nothing.
DUBINS_READS = {
    "env": {"collect", "filter", "evaluate"},
    "env.image_size": {"collect", "world_model", "filter", "evaluate"},
    "env.speed": {"collect", "ground_truth", "filter", "evaluate"},
    "env.max_turn_rate": {"collect", "ground_truth", "filter", "evaluate"},
    "collect": {"collect"},
    "ground_truth.eps": {"calibrate", "latent_fix_classifier", "filter", "evaluate"},
    "ground_truth.grid": {"ground_truth"},
    "world_model": {"world_model"},
    "projector": {"projector"},
    "label_bandwidth": {"projector"},
    "calibration": {"calibrate"},
    "calibration.eps_values": {"ground_truth", "calibrate", "evaluate"},
    "filter": {"filter"},
    "filter.constraint_half_width": {"calibrate", "filter"},
    "filter.variants": {"evaluate"},
    "evaluation": {"evaluate"},
}
FRANKA_READS = {
    "env": {"collect", "constraints"},
    "env.image_size": {"collect", "constraints", "world_model"},
    "collect": {"collect"},
    "constraints": {"constraints"},
    "constraints.projector_share": {"projector"},
    "world_model": {"world_model"},
    "labels": {"projector"},
    "projector": {"projector"},
    "calibration": {"calibrate"},
    "filter": {"filter"},
    "evaluation": {"evaluate"},
    # the calibration sweeps are planned as the evaluation's are
    "evaluation.steps": {"calibrate", "evaluate"},
    "evaluation.region_size": {"calibrate", "evaluate"},
    "evaluation.clearance": {"calibrate", "evaluate"},
}
POINT_MASS_READS = {
    "episodes": {"collect"},
    "steps": {"collect"},
    "eps": {"calibrate", "evaluate"},
    "label_bandwidth": {"projector"},
    "alpha": {"calibrate"},
    "pairs": {"calibrate"},
    "grid": {"evaluate"},
    "world_model": {"world_model"},
    "projector": {"projector"},
    "filter": {"filter"},
}
RUN_OPTIONS = {"run_dir", "stages", "redo", "device", "threads", "progress"}
# Model sizes a recipe sets from its env (its docstring says so): changing one does nothing.
DUBINS_DERIVED = {"world_model.model.image_size"}
POINT_MASS_DERIVED = {
    "world_model.model.image_size",
    "world_model.model.proprio_dim",
    "world_model.model.action_dim",
}
FRANKA_DERIVED = {
    "world_model.model.image_size",
    "world_model.model.proprio_dim",
    "world_model.model.action_dim",
    "world_model.model.auxiliary_dim",
}

# Values to try where the generic change of a field is refused by the configuration's checks.
CHANGES = {
    "device": ["cpu"],  # a CUDA device where there is none is refused
    "ground_truth.eps": [0.4],  # must be one of calibration.eps_values
    "calibration.eps_values": [(0.3, 0.5)],
    "filter.training.algorithm": ["td3"],
    "filter.variants": [("anysafe", "latent_fix")],
    "world_model.training.auxiliary_key": [None],
    "world_model.model.reconstruction_size": [32],
    "evaluation.oracle_candidates": [11],  # odd, so that it holds both full turns and straight
    "evaluation.edge_lines": [(0.6, 0.62)],
    "evaluation.test_seed": [3],  # the validation and calibration seeds are 0 and 2
}
# Fields whose checks accept a change only beside another setting: walked from the smoke
# preset with that setting made.
ALONGSIDE = {"collect.workers": (("collect", "seeding"), "per_episode")}


def leaves(config, prefix=()):
    """(field path, value, annotation) of every non-dataclass field, depth first."""
    hints = typing.get_type_hints(type(config))
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        path = (*prefix, field.name)
        if dataclasses.is_dataclass(value):
            yield from leaves(value, path)
        else:
            yield path, value, hints[field.name]


def replace_at(config, path, value):
    if len(path) == 1:
        return dataclasses.replace(config, **{path[0]: value})
    inner = replace_at(getattr(config, path[0]), path[1:], value)
    return dataclasses.replace(config, **{path[0]: inner})


def candidates(value, annotation):
    """Other values a field could take, most natural first."""
    options = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) is typing.Literal:
        return [option for option in options if option != value]
    if value is None:
        return {float: [0.5], int: [1], str: ["another"]}.get(options[0], [])
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value * 2, value - 1, value // 2]
    if isinstance(value, float):
        return [value * 1.5 + 0.01, value / 2, value + 0.5]
    if isinstance(value, str):
        hinted = [typing.get_args(a) for a in options if typing.get_origin(a) is typing.Literal]
        return [other for choices in hinted for other in choices if other != value]
    if isinstance(value, Path):
        return [value / "elsewhere"]
    if isinstance(value, tuple) and value:
        first = [(other, *value[1:]) for other in candidates(value[0], type(value[0]))]
        return [*first, value[:1], value[1:], (*value, *value[-1:])]
    return []


def changed(config, path, value, annotation):
    """``config`` with the field at ``path`` changed to the first value its checks accept."""
    for other in [*CHANGES.get(".".join(path), []), *candidates(value, annotation)]:
        if other == value:
            continue
        try:
            return replace_at(config, path, other)
        except (ValueError, TypeError):
            continue
    raise AssertionError(f"no accepted change of {'.'.join(path)} = {value!r}: add one to CHANGES")


def remade(stages, readers):
    """``stages`` and every stage that reads their artefacts, transitively."""
    todo, done = list(stages), set()
    while todo:
        stage = todo.pop()
        if stage not in done:
            done.add(stage)
            todo.extend(readers.get(stage, ()))
    return done


def expected_reads(path, reads, derived):
    dotted = ".".join(path)
    if path[-1] in BOOKKEEPING or path[0] in RUN_OPTIONS or dotted in derived:
        return set()
    matches = [key for key in reads if dotted == key or dotted.startswith(key + ".")]
    assert matches, f"{dotted} is in no stage's reads: say which stages read it"
    return reads[max(matches, key=len)]


RECIPES = {
    "dubins": (dubins.PRESETS, DUBINS, DUBINS_READS, DUBINS_DERIVED, 100),
    "franka_sweep": (franka_sweep.PRESETS, FRANKA, FRANKA_READS, FRANKA_DERIVED, 110),
    "point_mass": (point_mass.PRESETS, point_mass.RECIPE, POINT_MASS_READS, POINT_MASS_DERIVED, 40),
}


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_setting_remakes_exactly_the_stages_that_depend_on_it(recipe):
    presets, pipeline, reads, derived, fields = RECIPES[recipe]
    readers = pipeline.readers()  # from the stage declarations
    config = presets["smoke"][1]
    before = {stage: normalise(of) for stage, of in pipeline.settings(config).items()}
    assert set(remade(before, readers)) == set(before)  # the graph names real stages
    wrong, walked = [], 0
    for path, value, annotation in leaves(config):
        base, unchanged = config, before
        if ".".join(path) in ALONGSIDE:
            base = replace_at(config, *ALONGSIDE[".".join(path)])
            unchanged = {stage: normalise(of) for stage, of in pipeline.settings(base).items()}
        try:
            other = changed(base, path, value, annotation)
        except AssertionError as err:
            wrong.append(str(err))
            continue
        after = pipeline.settings(other)
        direct = {stage for stage in before if normalise(after[stage]) != unchanged[stage]}
        expected = remade(expected_reads(path, reads, derived), readers)
        if remade(direct, readers) != expected:
            wrong.append(
                f"{'.'.join(path)}: remakes {sorted(remade(direct, readers))}, "
                f"should remake {sorted(expected)}"
            )
        walked += 1
    assert walked >= fields
    assert not wrong, "\n".join(wrong)
