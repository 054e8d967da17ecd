import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from anysafe_trl.pipeline.cli import run_recipe
from anysafe_trl.pipeline.runs import RunFolderBusy, run_folder_lock, run_in_processes, run_stages


@dataclass(frozen=True)
class _Config:
    run_dir: Path
    stages: tuple[str, ...] = ("only",)
    threads: int | None = None


def _presets(run_dir: Path) -> dict:
    return {"quick": ("the default", _Config(run_dir)), "smoke": ("small", _Config(run_dir))}


def test_a_second_process_on_a_run_folder_is_refused_with_the_holders_pid(tmp_path):
    with run_folder_lock(tmp_path):
        with pytest.raises(RunFolderBusy, match=f"in use by process {os.getpid()}"):
            with run_folder_lock(tmp_path):
                pass
    with run_folder_lock(tmp_path):  # released when the first one ended
        pass


def test_stages_run_under_the_lock_and_a_busy_folder_ends_with_one_line(tmp_path, capsys):
    seen = []

    def stage(config):
        with pytest.raises(RunFolderBusy):  # the stage runs while the folder is locked
            with run_folder_lock(config.run_dir):
                pass
        seen.append(config.run_dir)
        return config.run_dir

    assert run_stages({"only": stage}, _Config(tmp_path)) == {"only": tmp_path}
    assert seen == [tmp_path]
    with run_folder_lock(tmp_path):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe(_presets(tmp_path), lambda c: run_stages({"only": stage}, c), "d", [])
    assert "in use by process" in str(exit_info.value.code)


def test_stages_run_on_the_configured_threads_and_the_previous_count_comes_back(tmp_path):
    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(3)
        run_stages(
            {"only": lambda config: seen.append(torch.get_num_threads())},
            _Config(tmp_path, threads=1),
        )
        assert seen == [1]
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupt_ends_with_a_short_message_and_a_nonzero_code(tmp_path, capsys, signum, code):
    def interrupted(config):
        signal.raise_signal(signum)

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as exit_info:
        run_recipe(_presets(tmp_path), interrupted, "d", [])
    assert exit_info.value.code == code
    assert "run the same command again to resume" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before  # the recipe's handler is gone


def test_an_unknown_preset_lists_the_presets(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe(_presets(tmp_path), lambda c: None, "d", ["quikc"])
    assert (
        str(exit_info.value.code) == "error: unknown preset 'quikc'; the presets are quick, smoke."
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (["--calibration.alpha", "1.5"], "alpha must be in (0, 1)"),
        (["--ground-truth.eps", "0.45"], "must include the ground truth's eps 0.45"),
        (["--world-model.training.steps", "0"], "steps must be an int >= 1"),
        (["--collect.test-episodes", "0"], "test_episodes must be an int >= 1"),
        (["--evaluation.fallback-candidates", "1"], "fallback_candidates must be 0"),
    ],
)
def test_bad_settings_stop_the_recipe_before_any_stage(tmp_path, capsys, override, message):
    from recipes.dubins.__main__ import main

    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(["smoke", "--run-dir", str(run_dir), *override])
    assert exit_info.value.code == 2
    assert message in " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert not run_dir.exists()


def test_franka_settings_are_checked_when_built():
    from recipes.franka_sweep.config import SweepCalibrationConfig, SweepCollectConfig

    with pytest.raises(ValueError, match=r"alphas must be in \(0, 1\), got 0.0"):
        SweepCalibrationConfig(alphas=(0.1, 0.0))
    with pytest.raises(ValueError, match="steps must be an int >= 1"):
        SweepCollectConfig(steps=0)


def test_a_run_removes_what_interrupted_writes_left_and_nothing_else(tmp_path):
    import tempfile

    from anysafe_trl._io import atomic_path, staging_prefix

    (tmp_path / "filters").mkdir()
    kept = [
        tmp_path / "metrics.json",
        tmp_path / "filters" / "anysafe.pt",
        tmp_path / ".hidden",
        tmp_path / ".notes.markdown",  # a user's file, shaped like tempfile's names
    ]
    for path in kept:
        path.write_text("x")
    left = [
        Path(tempfile.mkdtemp(prefix=staging_prefix("dataset"), dir=tmp_path)),
        Path(tempfile.mkstemp(prefix=staging_prefix("anysafe.pt"), dir=tmp_path / "filters")[1]),
    ]
    (left[0] / "train").mkdir()
    with pytest.raises(KeyboardInterrupt), atomic_path(tmp_path / "report.md") as staging:
        staging.write_text("half")
        raise KeyboardInterrupt  # atomic_path cleans up after itself when it can
    run_stages({"only": lambda config: config.run_dir}, _Config(tmp_path))
    assert all(path.exists() for path in kept)
    assert not any(path.exists() for path in left)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".hidden",
        ".lock",
        ".notes.markdown",
        "filters",
        "metrics.json",
    ]


def _process_and_threads(job):
    together, name = job
    if name == "fail":
        raise RuntimeError("job failed")
    if together is not None:
        together.wait(timeout=60)  # both jobs at once, or the barrier breaks
    return os.getpid(), torch.get_num_threads()


_KILLED_CALLER = """
import os, sys, time
from anysafe_trl.pipeline.runs import run_in_processes

def job(path):
    path.write_text(str(os.getpid()))
    time.sleep(300)

if __name__ == "__main__":
    from pathlib import Path
    folder = Path(sys.argv[1])
    run_in_processes(job, [folder / "a", folder / "b"], workers=2)
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie that nobody reaps has ended)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


@pytest.mark.skipif(sys.platform != "linux", reason="the workers' parent-death signal is Linux's")
def test_workers_die_with_a_caller_killed_by_sigkill(tmp_path):
    import subprocess

    script = tmp_path / "caller.py"
    script.write_text(_KILLED_CALLER)
    environment = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    caller = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=environment)
    started = [tmp_path / "a", tmp_path / "b"]
    deadline = time.monotonic() + 120
    while not all(path.exists() and path.read_text() for path in started):
        assert time.monotonic() < deadline and caller.poll() is None, "the workers never started"
        time.sleep(0.2)
    workers = [int(path.read_text()) for path in started]
    caller.send_signal(signal.SIGKILL)
    caller.wait()
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in workers)


def test_jobs_run_in_separate_single_threaded_processes_and_errors_come_back():
    with multiprocessing.get_context("spawn").Manager() as manager:
        together = manager.Barrier(2)
        results = run_in_processes(_process_and_threads, [(together, "a"), (together, "b")], 2)
    assert len({pid for pid, _ in results}) == 2 and os.getpid() not in {p for p, _ in results}
    assert all(threads == 1 for _, threads in results)
    # One job: it runs here.
    assert run_in_processes(_process_and_threads, [(None, "a")], workers=2)[0][0] == os.getpid()
    with pytest.raises(RuntimeError, match="job failed"):
        run_in_processes(_process_and_threads, [(None, "a"), (None, "fail")], workers=2)
