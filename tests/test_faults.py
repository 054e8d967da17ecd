"""The fault matrix: each way a run can go wrong, on a copy of one finished Dubins smoke run.

Every row names what it breaks and the outcome it expects; "one-line error, nothing deleted"
means that the command ends with a single ``error: ...`` line that names the problem and that
every file of the run folder is still there, byte for byte.
"""

import hashlib
import json
import shutil

import pytest
import torch

from conftest import SMOKE_THREADS
from recipes.dubins.__main__ import main

SMOKE = ["smoke", "--no-progress", "--threads", str(SMOKE_THREADS)]


@pytest.fixture
def finished_run(finished_dubins_smoke):
    return finished_dubins_smoke


@pytest.fixture
def run_copy(finished_run, tmp_path):
    folder = tmp_path / "run"
    shutil.copytree(finished_run, folder)
    return folder


def contents(folder):
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file() and path.name != ".lock"
    }


def one_line_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as ended:
        main(argv)
    message = str(ended.value.code)
    assert message.startswith("error: ") and "\n" not in message, message
    assert "Traceback" not in capsys.readouterr().err
    return message


def write(text):
    return lambda folder: (folder / "world_model.pt.inputs.json").write_text(text)


@pytest.mark.parametrize(
    "case, damage, named",
    [
        ("sidecar that is not JSON", write("{"), "world_model.pt.inputs.json"),
        ("sidecar that is not a record", write("[1, 2]"), "world_model.pt.inputs.json"),
    ],
)
def test_a_corrupt_record_gives_one_line_and_deletes_nothing(run_copy, capsys, case, damage, named):
    damage(run_copy)
    before = contents(run_copy)
    message = one_line_error([*SMOKE, "--run-dir", str(run_copy)], capsys)
    assert named in message, case
    assert contents(run_copy) == before


def test_a_run_dir_that_is_a_file_gives_one_line_and_keeps_the_file(tmp_path, capsys):
    path = tmp_path / "notes.txt"
    path.write_text("mine")
    message = one_line_error([*SMOKE, "--run-dir", str(path)], capsys)
    assert "is a file" in message and str(path) in message
    assert path.read_text() == "mine"


def test_a_run_dir_that_cannot_be_created_gives_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    message = one_line_error([*SMOKE, "--run-dir", str(tmp_path / "file" / "run")], capsys)
    assert "cannot write to the run folder" in message


@pytest.mark.parametrize(
    "option",
    [
        ["--threads", "0"],
        pytest.param(
            ["--device", "cuda"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present"),
        ),
        ["--device", "gpu7"],
        ["--evaluation.constraints", "500"],  # more than the held-out splits hold
    ],
)
def test_a_bad_run_option_is_refused_by_the_parser_before_any_work(tmp_path, capsys, option):
    folder = tmp_path / "run"
    with pytest.raises(SystemExit) as ended:
        main(["smoke", "--run-dir", str(folder), *option])
    assert ended.value.code == 2
    assert option[0].lstrip("-") in capsys.readouterr().err
    assert not folder.exists()


def test_a_users_hidden_file_in_the_run_dir_survives_the_cleanup(run_copy, capsys):
    notes = run_copy / ".notes.markdown"
    notes.write_text("mine")
    main([*SMOKE, "--run-dir", str(run_copy), "--stages", "report"])
    assert notes.read_text() == "mine"
    assert "removed" not in capsys.readouterr().out


def test_a_setting_that_fails_late_gives_one_line_and_deletes_nothing(run_copy, capsys):
    before = contents(run_copy)
    option = ["--world-model.training.slice-len", "500"]  # longer than any episode
    message = one_line_error([*SMOKE, "--run-dir", str(run_copy), *option], capsys)
    assert "no episode has 500 rows" in message
    assert contents(run_copy) == before  # the world model was put back with its record


def test_a_rerun_of_a_finished_run_remakes_nothing_and_adds_no_file(run_copy, capsys):
    before = contents(run_copy)
    main([*SMOKE, "--run-dir", str(run_copy)])
    out = capsys.readouterr().out
    assert "retraining" not in out and "remaking" not in out
    assert contents(run_copy).keys() == before.keys()  # no empty world_model.1.rrd


def test_a_stage_remade_in_a_copied_folder_writes_the_same_bytes(finished_run, run_copy, capsys):
    main([*SMOKE, "--run-dir", str(run_copy), "--stages", "calibrate", "--redo"])
    assert contents(run_copy)["calibration.pt"] == contents(finished_run)["calibration.pt"]
    main([*SMOKE, "--run-dir", str(run_copy), "--stages", "evaluate"])
    assert "remaking" not in capsys.readouterr().out  # the metrics stay current


def test_a_settings_change_removes_the_files_of_the_old_settings(run_copy, capsys):
    option = ["--calibration.eps-values", "0.5"]
    main([*SMOKE, "--run-dir", str(run_copy), *option, "--stages", "ground_truth", "calibrate"])
    assert not list(run_copy.glob("calibration-eps*"))
    assert len(list((run_copy / "ground_truth").glob("dubins_avoid_*.pt"))) == 1


def mounted_tmpfs(tmp_path, options):
    """A tmpfs mounted with ``options``, where this process may mount one; skipped elsewhere."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount)])
    if done.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root and mount rights)")
    yield mount
    subprocess.run(["umount", "--lazy", str(mount)], check=True)  # a recording may be open


@pytest.fixture
def small_disk(tmp_path):
    """A 200 MB tmpfs."""
    yield from mounted_tmpfs(tmp_path, "size=200m")


@pytest.fixture
def read_only_disk(tmp_path):
    """A read-only tmpfs (where root, who writes through permissions, cannot write either)."""
    yield from mounted_tmpfs(tmp_path, "ro,size=1m")


@pytest.mark.parametrize("folder", ["", "new"])
def test_a_read_only_run_dir_gives_one_line(read_only_disk, capsys, folder):
    run_dir = read_only_disk / folder  # existing, or to be created
    message = one_line_error([*SMOKE, "--run-dir", str(run_dir)], capsys)
    assert "cannot write to the run folder" in message and "Read-only" in message


def fill_disk(folder, leave: int):
    """Write a file that leaves ``leave`` bytes free on ``folder``'s disk."""
    free = shutil.disk_usage(folder).free
    with open(folder / "filler", "wb") as handle:
        handle.write(b"\0" * (free - leave))
    return folder / "filler"


def test_a_full_disk_mid_run_gives_one_line_and_resumes_once_space_is_freed(
    finished_run, small_disk, capsys
):
    run_dir = small_disk / "run"
    shutil.copytree(finished_run, run_dir)
    shutil.rmtree(run_dir / "filters")  # the filter stage, and what follows it, to redo
    filler = fill_disk(small_disk, leave=4 << 20)
    message = one_line_error([*SMOKE, "--run-dir", str(run_dir)], capsys)
    assert message.startswith("error: the disk is full") and "anysafe.pt" in message
    assert not list(run_dir.rglob(".anysafe-staging.*"))  # no half-written file is left
    filler.unlink()
    main([*SMOKE, "--run-dir", str(run_dir)])
    assert (run_dir / "filters" / "anysafe.pt").exists() and (run_dir / "report.md").exists()


def test_a_dataset_the_disk_cannot_hold_is_refused_before_it_is_written(small_disk, capsys):
    fill_disk(small_disk, leave=100 << 20)  # the smoke dataset is 79 MB, with 67 MB to spare
    run_dir = small_disk / "run"
    message = one_line_error([*SMOKE, "--run-dir", str(run_dir)], capsys)
    assert "to spare" in message and "dataset" in message
    assert not (run_dir / "dataset").exists()


def flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "artefact",
    [
        "dataset/metadata.json",
        "dataset/train/pixels.memmap",
        "world_model.pt",
        "projector.pt",
        "calibration.pt",
        "calibration-eps0.3.pt",
        "filters/anysafe.pt",
        "metrics.json",
        "ground_truth/*.pt",
    ],
)
def test_a_flipped_byte_in_any_artefact_is_refused_or_remade_never_reused(
    run_copy, capsys, artefact
):
    target = sorted(run_copy.glob(artefact))[0]
    flip_a_byte(target)
    try:
        main([*SMOKE, "--run-dir", str(run_copy)])
    except SystemExit as refused:  # refused: one line that names the file
        assert str(refused.code).startswith("error: ") and str(target) in str(refused.code)
        return
    out = capsys.readouterr().out  # remade: said so, and never reused
    assert f"reusing {target}" not in out
    assert f"{target} has changed since it was written" in out


@pytest.mark.parametrize(
    "option, stages, stale, first",
    [
        (["--calibration.alpha", "0.2"], ["report"], "metrics.json", "calibrate"),
        (["--calibration.alpha", "0.2"], ["evaluate", "report"], "calibration.pt", "calibrate"),
        (
            ["--world-model.training.steps", "6"],
            ["world_model", "evaluate", "report"],
            "projector.pt",
            "projector",
        ),
    ],
)
def test_a_subset_of_stages_that_would_read_stale_artefacts_is_refused_first(
    run_copy, capsys, option, stages, stale, first
):
    before = contents(run_copy)
    argv = [*SMOKE, "--run-dir", str(run_copy), *option, "--stages", *stages]
    message = one_line_error(argv, capsys)
    assert str(run_copy / stale) in message and f"add {first} and the stages after it" in message
    assert contents(run_copy) == before  # refused before any stage: config.json is not rewritten


# Runs a recipe that SIGKILLs itself right after the Nth checkpoint of one file is written.
KILLED_RUN = """
import os, signal, sys
from pathlib import Path
import anysafe_trl.resumable_training as training
target, after = sys.argv[1], int(sys.argv[2])
written = []
save = training.save_checkpoint
def save_then_die(path, kind, payload):
    save(path, kind, payload)
    written.append(Path(path).name)
    if written.count(target) == after:
        os.kill(os.getpid(), signal.SIGKILL)
training.save_checkpoint = save_then_die
from recipes.dubins.__main__ import main
main(sys.argv[3:])
"""


def measured(folder):
    metrics = json.loads((folder / "metrics.json").read_text())
    return {key: value for key, value in metrics.items() if key not in ("seconds", "run_dir")}


@pytest.mark.parametrize("checkpoint", ["world_model.pt", "anysafe.pt"])
def test_a_run_killed_mid_stage_resumes_to_the_same_metrics(finished_run, tmp_path, checkpoint):
    import subprocess
    import sys

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for kept in ("dataset", "ground_truth"):  # what comes before the world model
        shutil.copytree(finished_run / kept, run_dir / kept)
    argv = [*SMOKE, "--run-dir", str(run_dir)]
    killed = subprocess.run([sys.executable, "-c", KILLED_RUN, checkpoint, "1", *argv])
    assert killed.returncode == -9  # SIGKILL, after the stage's first checkpoint
    assert not (run_dir / "metrics.json").exists()
    main(argv)  # resumes from that checkpoint
    assert measured(run_dir) == measured(finished_run)
    written = checkpoint if checkpoint == "world_model.pt" else f"filters/{checkpoint}"
    assert contents(run_dir)[written] == contents(finished_run)[written]  # and the same bytes


def test_a_stage_remade_alone_gives_the_bits_of_the_full_run(run_copy):
    before = contents(run_copy)
    main([*SMOKE, "--run-dir", str(run_copy), "--stages", "projector", "--redo"])
    assert contents(run_copy) == before  # the projector, and so everything after it


def test_a_lock_left_by_a_dead_process_is_taken_over(run_copy, capsys):
    (run_copy / ".lock").write_text("999999999\n")  # the PID of no running process
    main([*SMOKE, "--run-dir", str(run_copy), "--stages", "report"])
    assert "in use" not in capsys.readouterr().out
    assert (run_copy / ".lock").read_text().strip() != "999999999"
