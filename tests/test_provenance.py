from recipes.common.provenance import is_current, record_inputs, record_resumable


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

    from recipes.common.provenance import ArtefactChanged, check_unchanged, has_changed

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
