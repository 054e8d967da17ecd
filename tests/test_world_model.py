import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from anysafe_trl.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.recording import RerunLogger
from anysafe_trl.tasks.dubins import DubinsCarParams, collect_dubins_dataset, dubins_probe_targets
from anysafe_trl.world_models import (
    RSSMConfig,
    RSSMWorldModel,
    RSSMWorldModelLoss,
    WorldModelTrainingConfig,
    load_world_model,
    train_world_model,
)
from anysafe_trl.world_models.loss import RSSMWorldModelLoss as _Loss

SMALL = RSSMConfig(image_size=32, stoch_dim=6, deter_dim=10, hidden_dim=12, channels=4)
TINY_TRAINING = WorldModelTrainingConfig(
    steps=4, batch_size=3, slice_len=5, checkpoint_every=2, log_every=1, image_every=2
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("wm") / "data"
    return collect_dubins_dataset(
        path, {"train": 8, "test": 4}, DubinsCarParams(image_size=32), seed=1, progress=False
    )


@pytest.fixture()
def model():
    torch.manual_seed(0)
    return RSSMWorldModel(SMALL)


@pytest.fixture()
def window(dataset):
    torch.manual_seed(1)
    return dataset.replay_buffer("train", batch_size=3, slice_len=6).sample()


def test_every_call_has_the_documented_keys_and_shapes(model, window):
    latents = model.observe(window)
    assert latents.batch_size == (3, 6)
    for key, size in [
        ("state", 6),
        ("belief", 10),
        ("latent", 16),
        ("post_mean", 6),
        ("prior_std", 6),
    ]:
        assert latents[key].shape == (3, 6, size)
    step = model.imagine(latents[:, -1].set("action", torch.zeros(3, 1)))
    assert step["latent"].shape == (3, 16) and step["state"].shape == (3, 6)
    single = model.encode_single(window[:, 0])
    assert set(single.keys()) == {"state", "belief", "latent"} and single["latent"].shape == (3, 16)
    decoded = model.decode(latents)
    assert decoded["reco_pixels"].shape == (3, 6, 3, 32, 32) and decoded["reco_proprio"].shape == (
        3,
        6,
        2,
    )


@pytest.mark.parametrize(
    "image_size, reconstruction, colours", [(64, 32, 1), (128, 128, 3), (128, 64, 1)]
)
def test_image_sizes_and_cheaper_reconstructions(image_size, reconstruction, colours):
    config = dataclasses.replace(
        SMALL, image_size=image_size, reconstruction_size=reconstruction, grayscale=colours == 1
    )
    model = RSSMWorldModel(config)
    frames = TensorDict(
        pixels=torch.randint(0, 256, (2, 3, image_size, image_size), dtype=torch.uint8),
        proprio=torch.zeros(2, 2),
        batch_size=[2],
    )
    latents = model.encode_single(frames)
    assert model.decode(latents)["reco_pixels"].shape == (
        2,
        colours,
        reconstruction,
        reconstruction,
    )
    assert model.image_targets(frames["pixels"]).shape == (
        2,
        colours,
        reconstruction,
        reconstruction,
    )


def test_the_latent_at_t_has_seen_the_action_before_t_only(model, window):
    reference = model.observe(window, sample=False)["latent"]
    changed = window.clone()
    changed["prev_action"][:, 4] += 0.5
    latents = model.observe(changed, sample=False)["latent"]
    torch.testing.assert_close(latents[:, :4], reference[:, :4])
    assert not torch.allclose(latents[:, 4], reference[:, 4])


def test_a_window_from_a_zero_state_ignores_its_first_action(model, window):
    reference = model.observe(window, sample=False)["latent"]
    changed = window.clone()
    changed["prev_action"][:, 0] += 0.5
    torch.testing.assert_close(model.observe(changed, sample=False)["latent"], reference)
    start = model.observe(window[:, :2], sample=False)[:, -1]
    with_start = model.observe(window[:, 2:], start, sample=False)["latent"]
    changed_start = changed[:, 2:].clone()
    changed_start["prev_action"][:, 0] += 0.5
    assert not torch.allclose(
        model.observe(changed_start, start, sample=False)["latent"][:, 0], with_start[:, 0]
    )
    torch.testing.assert_close(with_start, reference[:, 2:])


def test_is_init_restarts_from_a_zero_state(model, window):
    restarted = window.clone()
    restarted["is_init"][:] = False
    restarted["is_init"][:, 2] = True
    restarted["prev_action"][:, 2] = 0.0
    full = model.observe(restarted, sample=False)["latent"]
    fresh = model.observe(restarted[:, 2:], sample=False)["latent"]
    torch.testing.assert_close(full[:, 2:], fresh)


def test_encode_single_is_the_first_row_of_an_episode(model, window):
    first = window[:, :1].clone()
    first["prev_action"].zero_()
    torch.testing.assert_close(
        model.encode_single(window[:, 0])["latent"],
        model.observe(first, sample=False)["latent"][:, 0],
    )


def test_observe_episodes_matches_filtering_each_episode(model, dataset):
    rows = dataset["test"]
    latents = model.observe_episodes(rows, episodes_per_chunk=3)
    assert latents.batch_size == rows.batch_size
    ids, counts = torch.unique_consecutive(rows["episode"], return_counts=True)
    start = 0
    for count in counts.tolist():
        episode = rows[start : start + count].to_tensordict()
        expected = model.observe(episode.unsqueeze(0), sample=False)["latent"][0]
        torch.testing.assert_close(latents["latent"][start : start + count], expected)
        start += count


def test_row_latents_of_a_subset_equal_those_of_all_rows(model, dataset):
    from anysafe_trl.modules import labelled_latents, labelled_rows, row_latents

    rows = dataset["test"]
    everything = labelled_latents(model, rows, label_key="state")
    labelled = labelled_rows(rows, label_key="state")
    assert labelled.batch_size == everything.batch_size
    for key in ("state", "single_image", "episode", "image"):
        torch.testing.assert_close(labelled[key], everything[key])
    # Posterior and single-image rows of several episodes, out of order, one asked for twice.
    count = rows.shape[0]
    chosen = torch.tensor([count + 5, 7, count - 1, 2, count, 7, 3 * count // 4])
    torch.testing.assert_close(
        row_latents(model, rows, labelled[chosen]), everything["latent"][chosen]
    )
    assert row_latents(model, rows, labelled[:0]).shape == (0, model.config.latent_dim)
    with pytest.raises(KeyError, match="image"):
        row_latents(model, rows, labelled.exclude("image"))


def test_training_steps_reduce_the_loss_on_a_fixed_batch(model, window):
    loss = RSSMWorldModelLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def total():
        torch.manual_seed(5)
        values = loss(window)
        return values["loss_kl"] + values["loss_pixels"] + values["loss_proprio"]

    before = total().item()
    for _ in range(10):
        optimizer.zero_grad()
        total().backward()
        optimizer.step()
    assert total().item() < 0.9 * before


def test_foreground_weight_stresses_pixels_away_from_the_background(model, window):
    plain = RSSMWorldModelLoss(model)
    weighted = RSSMWorldModelLoss(model, foreground_weight=20.0)
    torch.manual_seed(3)
    plain_pixels = plain(window)["loss_pixels"]
    torch.manual_seed(3)
    weighted_pixels = weighted(window)["loss_pixels"]
    # the car's pixels differ from the mean image by up to ~1, so their error counts up to 21x
    assert plain_pixels < weighted_pixels < 21 * plain_pixels
    uniform = window.clone()
    uniform["pixels"].fill_(255)
    torch.manual_seed(3)
    same_plain = plain(uniform)["loss_pixels"]
    torch.manual_seed(3)
    torch.testing.assert_close(weighted(uniform)["loss_pixels"], same_plain)
    with pytest.raises(ValueError, match="foreground_weight"):
        RSSMWorldModelLoss(model, foreground_weight=-1.0)


def test_the_auxiliary_head_learns_its_target_without_reading_it(window):
    torch.manual_seed(0)
    model = RSSMWorldModel(dataclasses.replace(SMALL, auxiliary_dim=3))
    model.set_auxiliary_statistics(window["state"].flatten(0, 1))
    loss = RSSMWorldModelLoss(model, auxiliary_key="state")
    assert model.decode(model.observe(window))["reco_auxiliary"].shape == (3, 6, 3)
    # the head's target is not an input: changing it leaves the latents as they were
    other_targets = window.clone().set("state", torch.randn(3, 6, 3))
    torch.manual_seed(1)
    latents = model.observe(window)["latent"]
    torch.manual_seed(1)
    shuffled = model.observe(other_targets)["latent"]
    torch.testing.assert_close(latents, shuffled)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def auxiliary():
        torch.manual_seed(5)
        return loss(window)["loss_auxiliary"]

    before = auxiliary().item()  # about 3: one per entry, the targets' spread
    for _ in range(60):
        optimizer.zero_grad()
        auxiliary().backward()
        optimizer.step()
    assert auxiliary().item() < 0.3 * before


def test_the_auxiliary_key_and_head_must_agree(model, window):
    with pytest.raises(ValueError, match="auxiliary_dim 0"):
        RSSMWorldModelLoss(model, auxiliary_key="state")
    headed = RSSMWorldModel(dataclasses.replace(SMALL, auxiliary_dim=2))
    with pytest.raises(ValueError, match="auxiliary_dim 2"):
        RSSMWorldModelLoss(headed)
    with pytest.raises(ValueError, match="'state' has 3 entries per row"):
        RSSMWorldModelLoss(headed, auxiliary_key="state")(window)
    with pytest.raises(ValueError, match="auxiliary_weight must be >= 0"):
        RSSMWorldModelLoss(headed, auxiliary_key="state", auxiliary_weight=-1.0)
    with pytest.raises(KeyError, match="'objects' is not in the window"):
        RSSMWorldModelLoss(headed, auxiliary_key="objects")(window)
    with pytest.raises(ValueError, match="auxiliary_dim must be >= 0"):
        RSSMConfig(auxiliary_dim=-1)


def test_training_writes_a_checkpoint_that_reloads_identically(dataset, tmp_path, window):
    path = tmp_path / "wm.pt"
    trained = train_world_model(
        dataset, SMALL, TINY_TRAINING, path, logger=RerunLogger("wm", tmp_path), progress=False
    )
    reloaded = load_world_model(path)
    torch.testing.assert_close(
        reloaded.observe(window, sample=False)["latent"],
        trained.observe(window, sample=False)["latent"],
        rtol=0,
        atol=0,
    )
    assert (tmp_path / "wm.rrd").stat().st_size > 1000
    assert load_checkpoint(path, "rssm_world_model")["complete"]


def test_an_interrupted_training_resumes_to_the_same_weights(dataset, tmp_path, monkeypatch):
    reference = train_world_model(
        dataset, SMALL, TINY_TRAINING, tmp_path / "ref.pt", progress=False
    )
    calls = {"n": 0}
    original = _Loss.forward

    def interrupt_at_third_step(self, window):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, window)

    monkeypatch.setattr(_Loss, "forward", interrupt_at_third_step)
    with pytest.raises(KeyboardInterrupt):
        train_world_model(dataset, SMALL, TINY_TRAINING, tmp_path / "run.pt", progress=False)
    assert load_checkpoint(tmp_path / "run.pt", "rssm_world_model")["step"] == 2
    monkeypatch.undo()
    resumed = train_world_model(dataset, SMALL, TINY_TRAINING, tmp_path / "run.pt", progress=False)
    for (name, a), (_, b) in zip(
        reference.state_dict().items(), resumed.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


def test_a_finished_run_extends_and_refuses_another_dataset(dataset, tmp_path):
    path = tmp_path / "wm.pt"
    train_world_model(
        dataset, SMALL, TINY_TRAINING, path, logger=RerunLogger("wm", tmp_path), progress=False
    )
    longer = dataclasses.replace(TINY_TRAINING, steps=6, log_every=3)
    train_world_model(
        dataset, SMALL, longer, path, logger=RerunLogger("wm", tmp_path), progress=False
    )
    assert load_checkpoint(path, "rssm_world_model")["step"] == 6
    # The resumed part is recorded beside the first, which is kept.
    assert (tmp_path / "wm.1.rrd").stat().st_size > 0 and (tmp_path / "wm.rrd").exists()
    other = collect_dubins_dataset(
        tmp_path / "other", {"train": 8}, DubinsCarParams(image_size=32), seed=2, progress=False
    )
    with pytest.raises(CheckpointError, match=r"another run \(differs in \['dataset'\]"):
        train_world_model(other, SMALL, longer, path, progress=False)
    with pytest.raises(CheckpointError, match="past the 4 steps"):
        train_world_model(dataset, SMALL, TINY_TRAINING, path, progress=False)


def test_wrong_or_partial_checkpoints_fail_loudly(dataset, tmp_path):
    path = tmp_path / "wm.pt"
    train_world_model(dataset, SMALL, TINY_TRAINING, path, progress=False)
    with pytest.raises(CheckpointError, match="model_config.deter_dim"):
        train_world_model(
            dataset, dataclasses.replace(SMALL, deter_dim=12), TINY_TRAINING, path, progress=False
        )
    payload = load_checkpoint(path, "rssm_world_model")
    payload["state"]["model"] = {
        f"module.{key}": value for key, value in payload["state"].pop("model").items()
    }
    save_checkpoint(
        tmp_path / "prefixed.pt",
        "rssm_world_model",
        {k: v for k, v in payload.items() if k not in ("format", "kind")},
    )
    with pytest.raises(CheckpointError, match="Missing key"):
        load_world_model(tmp_path / "prefixed.pt")
    payload = load_checkpoint(path, "rssm_world_model")
    payload["model_config"]["stoch_dim"] = 7
    save_checkpoint(
        tmp_path / "reshaped.pt",
        "rssm_world_model",
        {k: v for k, v in payload.items() if k not in ("format", "kind")},
    )
    with pytest.raises(CheckpointError, match="size mismatch"):
        load_world_model(tmp_path / "reshaped.pt")
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_world_model(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="No checkpoint"):
        load_world_model(tmp_path / "absent.pt")


def test_bad_inputs_raise_clear_errors(model, window):
    with pytest.raises(ValueError, match=r"uint8 \[\.\.\., 3, 32, 32\]"):
        model.observe(window.clone().set("pixels", torch.zeros(3, 6, 3, 64, 64, dtype=torch.uint8)))
    with pytest.raises(KeyError, match="prev_action"):
        model.observe(window.exclude("prev_action"))
    broken = window.clone()
    broken["proprio"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model.observe(broken)
    with pytest.raises(ValueError, match="image_size"):
        RSSMConfig(image_size=48)
    with pytest.raises(ValueError, match="reconstruction_size"):
        RSSMConfig(image_size=32, reconstruction_size=64)


def test_imagination_env_specs_rollout_and_given_starts(model, window):
    bank = model.observe(window, sample=False).reshape(-1)
    env = LatentImaginationEnv(model, bank, num_envs=5, sample=False, seed=0)
    check_env_specs(env)
    assert env.rollout(10).batch_size == (5, 10)  # never ends on its own
    horizon = TransformedEnv(env, StepCounter(max_steps=4))
    rollout = horizon.rollout(10)
    assert rollout.batch_size == (5, 4)
    assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "terminated"].any()
    starts = bank[:5]
    td = env.reset(starts.select("state", "belief").clone(), set_state=True)
    torch.testing.assert_close(td["latent"], torch.cat((starts["state"], starts["belief"]), -1))
    td["action"] = torch.full((5, 1), 0.3)
    expected = model.imagine(td, sample=False)
    torch.testing.assert_close(env.step(td)["next", "latent"], expected["latent"])


def test_imagination_env_rejects_bad_banks_and_starts(model):
    with pytest.raises(ValueError, match="'belief'"):
        LatentImaginationEnv(model, TensorDict(state=torch.zeros(4, 6), batch_size=[4]))
    env = LatentImaginationEnv(model, model.initial_state(torch.Size([4])), num_envs=2)
    with pytest.raises(ValueError, match="NaN"):
        env.reset(
            TensorDict(
                state=torch.full((2, 6), float("nan")), belief=torch.zeros(2, 10), batch_size=[2]
            ),
            set_state=True,
        )


def test_imagination_env_with_a_multidimensional_action_and_a_transform_added_output():
    from torchrl.envs import UnaryTransform

    model = RSSMWorldModel(dataclasses.replace(SMALL, action_dim=3))
    bank = model.initial_state(torch.Size([8]))
    bank["state"].normal_()
    env = LatentImaginationEnv(model, bank, num_envs=4, seed=1)
    assert env.action_spec.shape == (4, 3)
    margin = UnaryTransform(
        ["latent"], ["margin"], fn=lambda latent: latent.norm(dim=-1, keepdim=True)
    )
    transformed = TransformedEnv(env, margin)
    check_env_specs(transformed)
    rollout = transformed.rollout(5)
    torch.testing.assert_close(
        rollout["next", "margin"], rollout["next", "latent"].norm(dim=-1, keepdim=True)
    )


class StateAsLatent:
    """A stand-in world model whose latent is exactly the probe's target, stepped by the true
    dynamics: a correct probe scores it near-perfectly."""

    config = RSSMConfig()

    def eval(self):
        return self

    def parameters(self):
        return iter([torch.zeros(0)])

    def observe(self, window, sample=False):
        latent = dubins_probe_targets(window["state"])
        return TensorDict(state=window["state"], latent=latent, batch_size=window.batch_size)

    def imagine(self, td, sample=False):
        from anysafe_trl.tasks.dubins import dubins_step

        following = dubins_step(td["state"], td["action"], DubinsCarParams())
        latent = dubins_probe_targets(following)
        return TensorDict(state=following, latent=latent, batch_size=td.batch_size)

    def encode_single(self, observations):
        return TensorDict(
            latent=torch.zeros(*observations.batch_size, 4), batch_size=observations.batch_size
        )


def test_probe_scores_each_kind_of_latent_against_the_right_rows(dataset):
    from anysafe_trl.evaluation import probe_world_model
    from anysafe_trl.tasks.dubins import dubins_probe_targets

    reports = probe_world_model(
        StateAsLatent(),
        dataset,
        targets=dubins_probe_targets,
        prior_steps=(1, 3),
        observed=4,
        windows=64,
        probe_steps=600,
    )
    assert set(reports) == {"posterior", "prior_1", "prior_3", "single", "single_own_probe"}
    assert reports["posterior"].count == 64 * 4 and reports["prior_3"].count == 64
    for name in ("posterior", "prior_1", "prior_3"):  # exact latents: a near-perfect probe
        assert reports[name].r2 > 0.97 and reports[name].position_rmse < 0.1, name
    assert reports["single"].r2 < 0.1  # a latent that holds nothing
    assert reports["single_own_probe"].r2 < 0.1
    with pytest.raises(ValueError, match="prior_steps"):
        probe_world_model(StateAsLatent(), dataset, targets=dubins_probe_targets, prior_steps=(0,))


def test_the_probe_neither_reads_nor_moves_the_global_generator(dataset):
    from anysafe_trl.evaluation import probe_world_model
    from anysafe_trl.tasks.dubins import dubins_probe_targets

    settings = {"prior_steps": (1,), "observed": 4, "windows": 16, "probe_steps": 20}
    reports = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        expected = torch.get_rng_state()
        reports.append(
            probe_world_model(StateAsLatent(), dataset, targets=dubins_probe_targets, **settings)
        )
        assert torch.equal(torch.get_rng_state(), expected)  # the caller's stream is untouched
    assert reports[0] == reports[1]  # and what came before cannot move a number
