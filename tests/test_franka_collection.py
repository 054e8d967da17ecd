"""The Franka dataset seeded per episode: one dataset in process or on torchrl's ParallelEnv."""

import os

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")

from anysafe_trl.tasks.franka_sweep import (  # noqa: E402
    FrankaSweepConfig,
    FrankaSweepEnv,
    SweepEpisodeScript,
    collect_franka_sweep_dataset,
    merge_franka_sweep_shards,
    simulate_sweep_episode,
)

EPISODES = {"train": 3, "test": 2}
STEPS = 4


@pytest.fixture(scope="module")
def parallel_datasets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("collection")
    return {
        workers: collect_franka_sweep_dataset(
            folder / f"workers{workers}",
            EPISODES,
            steps=STEPS,
            seeding="per_episode",
            workers=workers,
            progress=False,
        )
        for workers in (1, 2, 3)
    }


@pytest.mark.parametrize("workers", [2, 3])
def test_every_worker_count_collects_the_same_dataset(parallel_datasets, workers):
    one, many = parallel_datasets[1], parallel_datasets[workers]
    for split in EPISODES:
        assert set(one[split].keys()) == set(many[split].keys())
        for key in one[split].keys():
            assert torch.equal(one[split][key], many[split][key]), (split, key)
    assert one.metadata["seeding"] == many.metadata["seeding"] == "per_episode"
    assert one.fingerprint == many.fingerprint
    # The processes play chunks of episodes in any order; the rows come back in episode order.
    assert many["test"]["episode"].unique().tolist() == [3, 4]


def test_a_parallel_episode_is_the_episode_its_own_seed_plays_on_one_env(parallel_datasets):
    rows = parallel_datasets[2]["train"]
    episode = rows[rows["episode"] == 0]
    env = FrankaSweepEnv(FrankaSweepConfig())
    try:
        alone = simulate_sweep_episode(
            env, STEPS, scripted=bool(episode["scripted"][0]), rng=np.random.default_rng([0, 0])
        )
    finally:
        env.close()
    for key in ("pixels", "proprio", "object_positions", "prev_action", "terminated"):
        assert torch.equal(episode[key], alone[key]), key


def test_a_parallel_collection_leaves_the_callers_thread_settings_as_they_were(
    tmp_path, monkeypatch
):
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # a ParallelEnv of one worker would lower it to one
    try:
        collect_franka_sweep_dataset(
            tmp_path / "d", {"train": 2}, steps=2, seeding="per_episode", workers=2, progress=False
        )
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert "LP_NUM_THREADS" not in os.environ


def test_one_stream_records_no_per_episode_seeding(tmp_path):
    data = collect_franka_sweep_dataset(tmp_path / "d", {"train": 1}, steps=2, progress=False)
    assert "seeding" not in data.metadata


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_a_worker_count_below_one_is_refused(tmp_path, workers):
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        collect_franka_sweep_dataset(
            tmp_path / "d", {"train": 1}, steps=2, seeding="per_episode", workers=workers
        )


def test_one_stream_cannot_be_split_over_workers(tmp_path):
    with pytest.raises(ValueError, match="needs seeding='per_episode'"):
        collect_franka_sweep_dataset(tmp_path / "d", {"train": 1}, steps=2, workers=2)
    with pytest.raises(ValueError, match="seeding must be"):
        collect_franka_sweep_dataset(tmp_path / "d", {"train": 1}, steps=2, seeding="random")


def test_a_script_draws_its_reset_seed_goal_and_drift_first():
    rng = np.random.default_rng(3)
    script = SweepEpisodeScript(np.random.default_rng(3), scripted=True)
    assert script.reset_seed == int(rng.integers(2**31))
    assert script.goal.shape == (2,) and script.drift.shape == (3,)


def collect_shard(folder, index, count=2, **kwargs):
    settings = dict(steps=STEPS, seeding="per_episode", progress=False) | kwargs
    return collect_franka_sweep_dataset(
        folder / f"shard{index}-{count}", EPISODES, shard=(index, count), **settings
    )


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    folder = tmp_path_factory.mktemp("shards")
    # One shard on two local workers: shards and workers compose.
    return [collect_shard(folder, 0, workers=2), collect_shard(folder, 1)]


def test_merged_shards_are_the_dataset_of_one_collection(parallel_datasets, shards, tmp_path):
    assert shards[0].episode_ids("train") == [0, 2] and shards[1].episode_ids("test") == [4]
    merged = merge_franka_sweep_shards([shard.path for shard in reversed(shards)], tmp_path / "m")
    whole = parallel_datasets[1]
    assert merged.fingerprint == whole.fingerprint
    for split in EPISODES:
        for key in whole[split].keys():
            assert torch.equal(merged[split][key], whole[split][key]), (split, key)


def test_an_incomplete_or_mixed_set_of_shards_is_refused(parallel_datasets, shards, tmp_path):
    with pytest.raises(ValueError, match=r"has 2 shards; \[1\] missing"):
        merge_franka_sweep_shards([shards[0].path], tmp_path / "m")
    with pytest.raises(ValueError, match="are both shard 0"):
        merge_franka_sweep_shards([shards[0].path, shards[0].path], tmp_path / "m")
    other = collect_shard(tmp_path, 1, seed=1)
    with pytest.raises(ValueError, match=r"another collection .* differ in \['seed'\]"):
        merge_franka_sweep_shards([shards[0].path, other.path], tmp_path / "m")
    with pytest.raises(ValueError, match="is not a shard"):
        merge_franka_sweep_shards([shards[0].path, parallel_datasets[1].path], tmp_path / "m")
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    "shard, seeding, match",
    [
        ((2, 2), "per_episode", "0 <= index < count"),
        ((0,), "per_episode", "0 <= index < count"),
        ((0, 3), "per_episode", "need >= 3 episodes per split"),
        ((0, 2), "stream", "a shard needs seeding='per_episode'"),
    ],
)
def test_a_bad_shard_is_refused_by_name(tmp_path, shard, seeding, match):
    with pytest.raises(ValueError, match=match):
        collect_franka_sweep_dataset(
            tmp_path / "d", EPISODES, steps=STEPS, seeding=seeding, shard=shard, progress=False
        )
