from recipes.provenance import is_current, record_inputs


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
