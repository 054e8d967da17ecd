import json

import pytest
import torch
from tensordict import TensorDict

import anysafe_trl
from anysafe_trl.data import DatasetError, OfflineDataset, write_offline_dataset
from anysafe_trl.tasks.dubins import (
    DubinsCarParams,
    collect_dubins_dataset,
    dubins_step,
    render_dubins,
)

PARAMS = DubinsCarParams(image_size=16)
EPISODES = {"train": 12, "val": 3, "calibration": 4, "test": 3}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "dubins"
    return collect_dubins_dataset(path, EPISODES, PARAMS, seed=3, num_envs=5, progress=False)


def episodes_of(data):
    ids, counts = torch.unique_consecutive(data["episode"], return_counts=True)
    return list(zip(ids.tolist(), data.split(counts.tolist()), strict=True))


def test_round_trip_through_disk(dataset):
    again = OfflineDataset.load(dataset.path)
    assert again.split_names == ["train", "val", "calibration", "test"]
    for name in again.split_names:
        assert (again[name] == dataset[name]).all()
    meta = again.metadata
    assert meta["env_params"]["image_size"] == 16 and meta["seed"] == 3
    assert meta["library_version"] == anysafe_trl.__version__
    assert again["train"]["pixels"].shape[1:] == (3, 16, 16)


def test_splits_are_disjoint_whole_episodes(dataset):
    seen = set()
    for name, count in EPISODES.items():
        ids = dataset.episode_ids(name)
        assert len(ids) == count and torch.unique(dataset[name]["episode"]).tolist() == sorted(ids)
        assert seen.isdisjoint(ids)
        seen.update(ids)


def test_each_episode_follows_the_protocol(dataset):
    for name in dataset.split_names:
        for _, episode in episodes_of(dataset[name]):
            length = episode.shape[0]
            assert episode["step"].tolist() == list(range(length))
            assert episode["is_init"].squeeze(-1).tolist() == [True] + [False] * (length - 1)
            ended = (episode["terminated"] | episode["truncated"]).squeeze(-1)
            assert ended.tolist() == [False] * (length - 1) + [True]
            assert episode["state"][0, :2].abs().max() <= PARAMS.start_half_width
            if episode["terminated"][-1]:
                assert episode["state"][-1, :2].abs().max() > PARAMS.half_width
            else:
                assert length == PARAMS.max_steps + 1
            assert episode["prev_action"][0].item() == 0.0
            assert episode["prev_action"].abs().max() <= 1.0
            replayed = dubins_step(episode["state"][:-1], episode["prev_action"][1:], PARAMS)
            torch.testing.assert_close(replayed, episode["state"][1:])


def test_pixels_are_the_rendered_states(dataset):
    rows = dataset["val"]
    assert torch.equal(rows["pixels"][:], render_dubins(rows["state"][:], 16))


def test_collection_is_reproducible(tmp_path):
    first = collect_dubins_dataset(tmp_path / "a", {"train": 3}, PARAMS, seed=5, progress=False)
    second = collect_dubins_dataset(tmp_path / "b", {"train": 3}, PARAMS, seed=5, progress=False)
    third = collect_dubins_dataset(tmp_path / "c", {"train": 3}, PARAMS, seed=6, progress=False)
    assert torch.equal(first["train"]["state"], second["train"]["state"])
    assert not torch.equal(first["train"]["state"][:4], third["train"]["state"][:4])


def test_windows_never_cross_episodes(dataset):
    buffer = dataset.replay_buffer("train", batch_size=16, slice_len=5)
    for _ in range(20):
        windows = buffer.sample()
        assert windows.batch_size == (16, 5)
        assert (windows["episode"] == windows["episode"][:, :1]).all()
        assert (windows["step"].diff(dim=1) == 1).all()


def test_a_generator_makes_windows_reproducible_and_leaves_the_global_one_alone(dataset):
    from anysafe_trl.data import window_replay_buffer

    def windows(seed):
        generator = torch.Generator().manual_seed(seed)
        return window_replay_buffer(
            dataset["train"], batch_size=8, slice_len=4, generator=generator
        ).sample()

    torch.manual_seed(0)
    expected_draw = torch.rand(1)
    torch.manual_seed(0)
    first, again, other = windows(1), windows(1), windows(2)
    assert torch.equal(torch.rand(1), expected_draw)
    assert torch.equal(first["step"], again["step"]) and torch.equal(
        first["episode"], again["episode"]
    )
    assert not (
        torch.equal(first["step"], other["step"])
        and torch.equal(first["episode"], other["episode"])
    )


def test_windows_longer_than_every_episode_raise(dataset):
    with pytest.raises(DatasetError, match="no episode"):
        dataset.replay_buffer("train", batch_size=2, slice_len=PARAMS.max_steps + 2)


def copy_dataset(dataset, tmp_path):
    import shutil

    target = tmp_path / "copy"
    shutil.copytree(dataset.path, target)
    return target


def test_missing_folder_raises_naming_it(tmp_path):
    with pytest.raises(DatasetError, match="nowhere"):
        OfflineDataset.load(tmp_path / "nowhere")


def test_folder_without_metadata_is_incomplete(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    (path / "metadata.json").unlink()
    with pytest.raises(DatasetError, match="metadata.json"):
        OfflineDataset.load(path)


def test_truncated_split_file_raises(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    pixels = path / "train" / "pixels.memmap"
    pixels.write_bytes(pixels.read_bytes()[:100])
    with pytest.raises(DatasetError, match="'train'.*truncated or corrupt"):
        OfflineDataset.load(path)


def test_missing_split_folder_raises(dataset, tmp_path):
    import shutil

    path = copy_dataset(dataset, tmp_path)
    shutil.rmtree(path / "test")
    with pytest.raises(DatasetError, match="split 'test'"):
        OfflineDataset.load(path)


def rewrite_metadata(path, edit, *, reseal):
    """Edit a dataset's metadata; ``reseal`` updates its digest, as a faulty writer would."""
    from anysafe_trl.data.offline import _metadata_digest

    meta = json.loads((path / "metadata.json").read_text())
    edit(meta)
    if reseal:
        meta["metadata_sha256"] = _metadata_digest(meta)
    (path / "metadata.json").write_text(json.dumps(meta))


def test_row_count_mismatch_raises(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    rewrite_metadata(path, lambda meta: meta["splits"]["val"].update(rows=1), reseal=True)
    with pytest.raises(DatasetError, match="'val'.*rows"):
        OfflineDataset.load(path)


def test_edited_metadata_is_refused(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    rewrite_metadata(path, lambda meta: meta.update(seed=4), reseal=False)
    with pytest.raises(DatasetError, match="metadata.json has changed since it was written"):
        OfflineDataset.load(path)


def test_a_flipped_byte_in_a_split_file_is_refused_naming_the_file(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    state = path / "test" / "state.memmap"
    data = bytearray(state.read_bytes())
    data[len(data) // 2] ^= 0x01
    state.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"'test'.*state\.memmap has changed since it was"):
        OfflineDataset.load(path)
    # Without verification only sizes are checked: the flip goes through, as documented.
    assert not (OfflineDataset.load(path, verify=False)["test"] == dataset["test"]).all()


def test_a_dataset_written_without_digests_is_refused(dataset, tmp_path):
    path = copy_dataset(dataset, tmp_path)
    rewrite_metadata(path, lambda meta: meta.update(format="anysafe_trl.offline/1"), reseal=True)
    with pytest.raises(DatasetError, match="older version.*collect it again"):
        OfflineDataset.load(path)


def test_unexpected_parameters_raise(dataset):
    with pytest.raises(DatasetError, match="env_params"):
        OfflineDataset.load(dataset.path, expect={"env_params": {"image_size": 64}})


def test_interrupted_write_leaves_nothing(tmp_path):
    rows = TensorDict(
        episode=torch.zeros(4, dtype=torch.int64), obs=torch.zeros(4, 2), batch_size=[4]
    )

    def fail(name, stored):
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        write_offline_dataset(tmp_path / "d", {"train": rows}, {}, fill=fail)
    assert list(tmp_path.iterdir()) == []


def test_a_write_the_disk_cannot_hold_is_refused_before_it_starts(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    pixels = torch.zeros(1, 3, 64, 64, dtype=torch.uint8).expand(1000, 3, 64, 64)  # 12.3 MB
    rows = TensorDict(
        episode=torch.zeros(1000, dtype=torch.int64), pixels=pixels, batch_size=[1000]
    )
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9, 50 * 2**20))
    # the message gives the margin kept free beside the data, not only the data's size
    match = r"needs 12 MB \(and 67 MB to spare\), but .* has only 52 MB free"
    with pytest.raises(DatasetError, match=match):
        write_offline_dataset(
            tmp_path / "d", {"train": rows}, {}, placeholders=["pixels"], fill=lambda n, s: None
        )
    assert list(tmp_path.iterdir()) == []  # no staging folder left behind


def test_a_disk_that_fills_up_midway_gives_an_error_and_leaves_nothing(tmp_path, monkeypatch):
    import errno
    import os

    rows = TensorDict(
        episode=torch.zeros(4, dtype=torch.int64), obs=torch.zeros(4, 2), batch_size=[4]
    )
    reserved = []

    def full_after_one_file(descriptor, offset, length):
        if reserved:
            raise OSError(errno.ENOSPC, "No space left on device")
        reserved.append(length)

    monkeypatch.setattr(os, "posix_fallocate", full_after_one_file)
    with pytest.raises(DatasetError, match="disk filled up while writing the dataset .*/d"):
        write_offline_dataset(tmp_path / "d", {"train": rows}, {})
    assert reserved and list(tmp_path.iterdir()) == []


def test_no_data_byte_is_on_disk_before_its_space_is_reserved(tmp_path, monkeypatch):
    import os

    rows = TensorDict(
        episode=torch.zeros(2**16, dtype=torch.int64), obs=torch.ones(2**16, 32), batch_size=[2**16]
    )
    allocate, on_disk = os.posix_fallocate, {}

    def record_then_allocate(descriptor, offset, length):
        on_disk[length] = os.fstat(descriptor).st_blocks * 512  # bytes the file holds so far
        allocate(descriptor, offset, length)

    monkeypatch.setattr(os, "posix_fallocate", record_then_allocate)
    stored = write_offline_dataset(tmp_path / "d", {"train": rows}, {})
    assert {2**19, 2**23} <= set(on_disk)  # the episode and obs files, by size
    assert all(held < 2**16 for held in on_disk.values()), on_disk
    assert stored["train"]["obs"].sum().item() == 2**21


def test_broadcast_entries_are_stored_and_placeholders_need_a_fill(tmp_path):
    rows = TensorDict(
        episode=torch.zeros(4, dtype=torch.int64),
        task=torch.tensor([7.0]).expand(4),
        batch_size=[4],
    )
    stored = write_offline_dataset(tmp_path / "d", {"train": rows}, {})
    assert stored["train"]["task"].tolist() == [7.0] * 4
    with pytest.raises(ValueError, match="need a fill"):
        write_offline_dataset(tmp_path / "e", {"train": rows}, {}, placeholders=["task"])


def test_written_files_get_the_usual_permissions(dataset):
    import os

    umask = os.umask(0)
    os.umask(umask)
    assert dataset.path.stat().st_mode & 0o777 == 0o777 & ~umask
    assert (dataset.path / "metadata.json").stat().st_mode & 0o777 == 0o666 & ~umask


def test_existing_folder_is_not_overwritten(dataset):
    with pytest.raises(FileExistsError):
        collect_dubins_dataset(dataset.path, {"train": 1}, PARAMS, progress=False)


def test_bad_split_sizes_raise(tmp_path):
    with pytest.raises(ValueError, match="'train'"):
        collect_dubins_dataset(tmp_path / "x", {"train": 0}, PARAMS, progress=False)
    with pytest.raises(KeyError, match="unknown"):
        OfflineDataset.load(
            collect_dubins_dataset(tmp_path / "y", {"train": 1}, PARAMS, progress=False).path
        )["unknown"]


def test_nested_entries_are_digested_and_checked_too(tmp_path):
    rows = TensorDict(
        episode=torch.zeros(4, dtype=torch.int64),
        next=TensorDict(obs=torch.arange(4.0), batch_size=[4]),
        batch_size=[4],
    )
    dataset = write_offline_dataset(tmp_path / "d", {"train": rows}, {})
    files = dataset.metadata["splits"]["train"]["files"]
    nested = [name for name in files if name.startswith("next/")]
    assert nested and all(len(files[name]["sha256"]) == 64 for name in nested)
    data = bytearray((tmp_path / "d" / "train" / "next" / "obs.memmap").read_bytes())
    data[0] ^= 0x01
    (tmp_path / "d" / "train" / "next" / "obs.memmap").write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"next/obs\.memmap has changed"):
        OfflineDataset.load(tmp_path / "d")
