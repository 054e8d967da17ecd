import pytest

from anysafe_trl.pipeline.provenance import is_current, record_inputs, record_resumable


def test_saving_and_logging_intervals_do_not_make_an_artefact_stale(tmp_path):
    artefact, source = tmp_path / "filter.pt", tmp_path / "world_model.pt"
    artefact.write_text("weights")
    source.write_text("model")
    settings = {"training": {"lr": 1e-3, "checkpoint_every": 1000, "log_every": 100}, "horizon": 16}
    record_inputs(artefact, [source], settings)
    relogged = {"training": {"lr": 1e-3, "checkpoint_every": 10, "log_every": 1}, "horizon": 16}
    assert is_current(artefact, [source], relogged)
    assert not is_current(artefact, [source], {**settings, "horizon": 32})
    retuned = {"training": {"lr": 1e-4, "checkpoint_every": 1000, "log_every": 100}, "horizon": 16}
    assert not is_current(artefact, [source], retuned)
    source.write_text("another model")
    assert not is_current(artefact, [source], settings)


def test_an_artefact_changed_on_disk_is_not_current_and_its_readers_refuse_it(tmp_path):
    import pytest

    from anysafe_trl.pipeline.provenance import ArtefactChanged, check_unchanged, has_changed

    artefact, source = tmp_path / "metrics.json", tmp_path / "filter.pt"
    artefact.write_text('{"success": 0.9}')
    source.write_text("weights")
    record_inputs(artefact, [source], {})
    check_unchanged(artefact)
    assert is_current(artefact, [source], {}) and not has_changed(artefact)
    artefact.write_text('{"success": 1.0}')
    assert has_changed(artefact) and not is_current(artefact, [source], {})
    with pytest.raises(ArtefactChanged, match="metrics.json has changed since it was written"):
        check_unchanged(artefact)


def test_a_resumable_artefact_relies_on_its_own_check(tmp_path):
    artefact, source = tmp_path / "filter.pt", tmp_path / "world_model.pt"
    source.write_text("model")
    record_resumable(artefact, [source], {})  # recorded, then written at every checkpoint
    assert not is_current(artefact, [source], {})  # nothing written yet
    artefact.write_text("partial weights")
    assert is_current(artefact, [source], {})
    artefact.write_text("more weights")
    assert is_current(artefact, [source], {})


def _trained(tmp_path, settings):
    from anysafe_trl.pipeline.cache import replacing

    path, source = tmp_path / "world_model.pt", tmp_path / "dataset.json"
    source.write_text("rows")
    with replacing("world_model", [path], [source], settings, redo=False):
        path.write_text(f"trained with {settings}")
    return path, source


def test_a_change_that_fails_before_writing_puts_the_finished_artefact_back(tmp_path):
    import pytest

    from anysafe_trl.pipeline.cache import replacing

    path, source = _trained(tmp_path, {"steps": 3400})
    before = {p.name: p.read_text() for p in tmp_path.iterdir()}
    with (
        pytest.raises(ValueError),
        replacing("world_model", [path], [source], {"steps": 5}, redo=False),
    ):
        assert not path.exists()  # set aside while its replacement trains
        raise ValueError("a setting that fails late")
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == before
    assert is_current(path, [source], {"steps": 3400})


def test_an_interrupted_change_keeps_the_old_artefact_until_asked_for_again(tmp_path):
    import pytest

    from anysafe_trl.pipeline.cache import replacing

    path, source = _trained(tmp_path, {"steps": 3400})
    for steps in (5, 6):  # two interrupted changes: the first artefact set aside is kept
        with pytest.raises(KeyboardInterrupt):
            with replacing("world_model", [path], [source], {"steps": steps}, redo=False):
                path.write_text("a partial checkpoint")
                raise KeyboardInterrupt
    with replacing("world_model", [path], [source], {"steps": 3400}, redo=False):
        assert path.read_text() == "trained with {'steps': 3400}"  # put back, not retrained
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "dataset.json",
        "world_model.pt",
        "world_model.pt.inputs.json",
    ]


def test_a_finished_change_removes_what_it_replaced(tmp_path):
    from anysafe_trl.pipeline.cache import replacing

    path, source = _trained(tmp_path, {"steps": 3400})
    with replacing("world_model", [path], [source], {"steps": 5}, redo=False):
        path.write_text("trained with 5 steps")
    assert is_current(path, [source], {"steps": 5}) and path.read_text() == "trained with 5 steps"
    assert not any(p.name.startswith(".anysafe-previous.") for p in tmp_path.iterdir())


def test_an_artefact_whose_input_is_gone_is_not_current(tmp_path):
    artefact, source = tmp_path / "metrics.json", tmp_path / "filter.pt"
    artefact.write_text("{}")
    source.write_text("weights")
    record_inputs(artefact, [source], {})
    source.unlink()
    assert not is_current(artefact, [source], {})  # not FileNotFoundError: remade once it is back


def test_a_stage_cache_remakes_a_stale_artefact_and_keeps_the_old_one_if_it_fails(tmp_path):
    from anysafe_trl.pipeline.cache import StageCache
    from anysafe_trl.pipeline.graph import StageRecord

    source, path = tmp_path / "source.txt", tmp_path / "scores.txt"
    source.write_text("inputs")
    old = StageRecord((path,), (source,), {"pairs": 10})
    with StageCache("scores", old, redo=False).remaking():
        path.write_text("old")
    assert StageCache("scores", old, redo=False).reusable()
    new = StageCache("scores", StageRecord((path,), (source,), {"pairs": 20}), redo=False)
    assert not new.reusable()
    with pytest.raises(RuntimeError), new.remaking():
        raise RuntimeError("the stage failed before writing")
    assert path.read_text() == "old" and is_current(path, [source], {"pairs": 10})
    with new.remaking():
        path.write_text("new")
    assert is_current(path, [source], {"pairs": 20}) and new.reusable()


def test_a_stage_cache_names_the_unfinished_checkpoints(tmp_path):
    from anysafe_trl.checkpoints import CheckpointError
    from anysafe_trl.pipeline.cache import StageCache
    from anysafe_trl.pipeline.graph import StageRecord

    done, partial = tmp_path / "a.pt", tmp_path / "b.pt"

    def load(path):
        if path != done:
            raise CheckpointError(f"{path} is partial")

    cache = StageCache("filter", StageRecord((done, partial), (), None), redo=False)
    assert cache.unfinished(load) == [partial]
