import pytest
import torch
from torchrl.record.loggers import CSVLogger

from anysafe_trl.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from anysafe_trl.recording import RerunLogger
from anysafe_trl.resumable_training import ResumableTraining, random_state, set_random_state


def run(path, **overrides):
    settings = dict(
        total_steps=4,
        seed=0,
        fingerprint={"model": {"width": 8}, "lr": 0.1},
        checkpoint_every=2,
        progress=False,
    )
    settings.update(overrides)
    return ResumableTraining(path, "demo", **settings)


def fit(training, stop_at=None):
    """A tiny loop on the helper: one weight, SGD, noise from the global and a private generator."""
    weight = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([weight], lr=0.1)
    generator = torch.Generator().manual_seed(7)
    training.resume(
        weight=torch.nn.ParameterList([weight]), optimizer=optimizer, generator=generator
    )
    while not training.complete:
        if training.step == stop_at:
            raise KeyboardInterrupt
        target = torch.randn(1) + torch.rand(1, generator=generator)
        loss = (weight - target).pow(2).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        training.advance(extra=training.step)
    return weight.detach().clone()


def test_a_resumed_run_restores_every_generator_and_ends_where_an_uninterrupted_one_does(
    tmp_path,
):
    full = fit(run(tmp_path / "full.pt"))
    with pytest.raises(KeyboardInterrupt):
        fit(run(tmp_path / "cut.pt"), stop_at=3)
    torch.manual_seed(123)  # whatever happened in between is overwritten by the checkpoint
    assert torch.equal(fit(run(tmp_path / "cut.pt")), full)
    checkpoint = load_checkpoint(tmp_path / "cut.pt", "demo")
    assert checkpoint["complete"] and checkpoint["step"] == 4 and checkpoint["extra"] == 3


def test_another_run_is_refused_with_the_differing_settings_named(tmp_path):
    fit(run(tmp_path / "a.pt"))
    with pytest.raises(CheckpointError, match=r"differs in \['model.width'\]"):
        fit(run(tmp_path / "a.pt", fingerprint={"model": {"width": 9}, "lr": 0.1}))
    with pytest.raises(CheckpointError, match="past the 2 steps"):
        fit(run(tmp_path / "a.pt", total_steps=2))
    with pytest.raises(CheckpointError, match="'other' checkpoint, not 'demo'"):
        save_checkpoint(tmp_path / "b.pt", "other", {})
        fit(run(tmp_path / "b.pt"))
    save_checkpoint(tmp_path / "old.pt", "demo", {"model": {}, "step": 1})
    with pytest.raises(CheckpointError, match="older version"):
        fit(run(tmp_path / "old.pt"))


def test_settings_added_since_a_checkpoint_count_as_their_defaults(tmp_path):
    fit(run(tmp_path / "a.pt"))
    newer = {"model": {"width": 8, "depth": 2}, "lr": 0.1, "clip": None}
    defaults = {"model": {"depth": 2}, "clip": None}
    fit(run(tmp_path / "a.pt", fingerprint=newer, fingerprint_defaults=defaults))
    changed = {"model": {"width": 8, "depth": 3}, "lr": 0.1, "clip": None}
    with pytest.raises(CheckpointError, match="model.depth"):
        fit(run(tmp_path / "a.pt", fingerprint=changed, fingerprint_defaults=defaults))


def test_values_go_to_any_torchrl_logger_and_bad_settings_are_named(tmp_path):
    logger = CSVLogger("demo", log_dir=str(tmp_path))
    training = run(None, total_steps=3, log_every=2, logger=logger)
    logged = []
    while not training.complete:
        training.advance()
        if training.log_due:
            logged.append(training.step)
            training.log({"loss": float(training.step)})
    assert logged == [2, 3]  # every log_every, and the last
    assert (tmp_path / "demo" / "scalars" / "loss.csv").read_text().count("\n") == 2
    with pytest.raises(TypeError, match="torchrl Logger"):
        run(None, logger="runs/log.txt")
    with pytest.raises(ValueError, match="total_steps"):
        run(None, total_steps=0)
    with pytest.raises(ValueError, match="no output file"):
        run(None).save()


def test_the_random_state_round_trips():
    state = random_state()
    first = torch.rand(3)
    set_random_state(state)
    assert torch.equal(torch.rand(3), first)


def test_rerun_logger_keeps_earlier_recordings_and_logs_videos_and_settings(tmp_path):
    first = RerunLogger("wm", tmp_path)
    first.log_metrics({"loss/total": 1.0}, step=0)
    first.shutdown()
    second = RerunLogger("wm", tmp_path)
    second.log_video("frames", torch.zeros(3, 3, 4, 4, dtype=torch.uint8), step=5)
    second.log_hparams({"lr": 0.1})
    second.log_histogram("values", torch.randn(100), step=1)
    second.shutdown()
    assert first.path.name == "wm.rrd" and second.path.name == "wm.1.rrd"
    assert second.path.stat().st_size > first.path.stat().st_size > 0
    replaced = RerunLogger("wm", tmp_path, overwrite=True)
    assert replaced.path.name == "wm.rrd"
    with pytest.raises(ValueError, match=r"uint8 \[N, C, H, W\]"):
        replaced.log_image("bad", torch.zeros(3, 4, 4))


def test_a_callables_fingerprint_holds_what_it_computes_not_where_it_lives():
    import functools

    from anysafe_trl.modules import position_kernel_similarity
    from anysafe_trl.resumable_training import callable_fingerprint

    def kernel(width):
        return functools.partial(position_kernel_similarity, bandwidth=width)

    assert callable_fingerprint(kernel(0.35)) == callable_fingerprint(kernel(0.35))
    assert callable_fingerprint(kernel(0.35)) != callable_fingerprint(kernel(0.5))
    assert " at 0x" not in callable_fingerprint(kernel(0.35))
    doubled, shifted = (lambda x: 2 * x), (lambda x: x + 2)
    assert callable_fingerprint(doubled) != callable_fingerprint(shifted)
    first, second = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)  # other weights
    assert callable_fingerprint(first) != callable_fingerprint(second)


def test_a_callables_fingerprint_is_the_same_in_two_processes():
    # Each process defines the callables afresh (nothing pickled): a partial, a lambda, a
    # closure; their fingerprints must not depend on addresses or on the process.
    import subprocess
    import sys

    code = (
        "import functools\n"
        "from anysafe_trl.modules import position_kernel_similarity\n"
        "from anysafe_trl.resumable_training import callable_fingerprint\n"
        "def scaled(factor):\n"
        "    def similarity(a, b):\n"
        "        return factor * (a - b)\n"
        "    return similarity\n"
        "kernel = functools.partial(position_kernel_similarity, bandwidth=0.35, dims=2)\n"
        "for function in (kernel, lambda a, b: a * b, scaled(3.0)):\n"
        "    print(callable_fingerprint(function))\n"
    )
    printed = [
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.splitlines()
        for _ in range(2)
    ]
    assert len(printed[0]) == 3 and printed[0] == printed[1]
    assert "bandwidth=0.35" in printed[0][0] and " at 0x" not in "".join(printed[0])
