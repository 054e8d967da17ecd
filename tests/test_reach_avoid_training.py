import dataclasses

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, Transform

from anysafe_trl.checkpoints import CheckpointError
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import CosineMargin
from anysafe_trl.objectives import (
    ReachAvoidTrainingConfig,
    check_reach_avoid_batch,
    load_safety_networks,
    train_reach_avoid,
)
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

CONFIG = ReachAvoidTrainingConfig(
    updates=30,
    batch_size=32,
    frames_per_batch=32,
    updates_per_batch=10,
    random_frames=32,
    hidden=(16, 16),
    constraint_embed=8,
    gamma_anneal_updates=20,
    checkpoint_every=10,
    log_every=10,
)


def imagination_env(margin=None, seed=0):
    torch.manual_seed(seed)
    model = RSSMWorldModel(
        RSSMConfig(image_size=32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4)
    )
    starts = model.initial_state(torch.Size([20])).apply(torch.randn_like)
    relabel = ConstraintRelabel(
        torch.randn(30, 10), margin or CosineMargin(torch.nn.Identity()), seed=0
    )
    return TransformedEnv(
        LatentImaginationEnv(model, starts, num_envs=8, max_steps=4, seed=0), relabel
    )


def test_training_writes_networks_that_reload_and_a_recording(tmp_path):
    networks = train_reach_avoid(
        imagination_env(),
        CONFIG,
        tmp_path / "f.pt",
        recording=tmp_path / "f.rrd",
        metadata={"variant": "demo"},
        progress=False,
    )
    loaded = load_safety_networks(tmp_path / "f.pt")
    td = imagination_env().reset()
    torch.testing.assert_close(networks.value(td), loaded.value(td))
    assert loaded.metadata == {"variant": "demo"}
    assert (tmp_path / "f.rrd").stat().st_size > 0


def test_an_interrupted_run_resumes_and_a_finished_one_returns_at_once(tmp_path, monkeypatch):
    import anysafe_trl.objectives.training as training

    full = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "full.pt", progress=False)
    saves = []
    original = training._save

    def save_then_stop(*args, **kwargs):
        original(*args, **kwargs)
        saves.append(args[5])
        if len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "_save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train_reach_avoid(imagination_env(), CONFIG, tmp_path / "cut.pt", progress=False)
    monkeypatch.setattr(training, "_save", original)
    with pytest.raises(CheckpointError, match="partial"):
        load_safety_networks(tmp_path / "cut.pt")
    resumed = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "cut.pt", progress=False)
    assert torch.load(tmp_path / "cut.pt", weights_only=True)["updates"] == CONFIG.updates
    td = imagination_env().reset()
    assert torch.isfinite(resumed.value(td)).all()
    again = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "full.pt", progress=False)
    torch.testing.assert_close(again.value(td), full.value(td))
    other = dataclasses.replace(CONFIG, tau=0.1)
    with pytest.raises(CheckpointError, match="tau"):
        train_reach_avoid(imagination_env(), other, tmp_path / "full.pt", progress=False)


class NaNMargin(torch.nn.Module):
    def forward(self, latent, constraint):
        return torch.full((*latent.shape[:-1], 1), float("nan"))


def test_bad_inputs_fail_before_any_update(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        train_reach_avoid(imagination_env(NaNMargin()), CONFIG, tmp_path / "a.pt", progress=False)
    assert not (tmp_path / "a.pt").exists()
    bare = imagination_env().base_env
    with pytest.raises(KeyError, match="constraint"):
        train_reach_avoid(bare, CONFIG, tmp_path / "b.pt", progress=False)
    with pytest.raises(ValueError, match="gamma|discounts"):
        ReachAvoidTrainingConfig(gamma_final=1.0)
    batch = imagination_env().rollout(2)
    with pytest.raises(ValueError, match="expect 3"):
        check_reach_avoid_batch(batch, margin_key="margin", in_keys=["latent"], constraint_dim=3)
    with pytest.raises(KeyError, match="margin2"):
        check_reach_avoid_batch(batch, margin_key="margin2", in_keys=["latent"])


def test_the_constraint_size_is_checked_by_the_networks():
    from tensordict import TensorDict

    from anysafe_trl.modules import make_constraint_actor

    actor = make_constraint_actor(10, 10, 1, hidden=(8,), constraint_embed=4)
    td = TensorDict(latent=torch.randn(2, 10), constraint=torch.randn(2, 7), batch_size=[2])
    with pytest.raises(ValueError, match="constraint has 7 entries"):
        actor(td)


def test_actions_outside_the_actors_range_are_refused(tmp_path):
    from anysafe_trl.envs import DubinsCarEnv

    class WideActions(DubinsCarEnv):
        def __init__(self):
            super().__init__(num_envs=2, from_pixels=False)
            from torchrl.data import Bounded

            self.set_spec_lock_(False)
            self.action_spec = Bounded(-2.0, 2.0, (2, 1))
            self.set_spec_lock_(True)

    class StateLatent(Transform):
        def _call(self, td):
            return td.set("latent", td["state"])

        def _reset(self, td, td_reset):
            return self._call(td_reset)

        def transform_observation_spec(self, spec):
            spec["latent"] = spec["state"].clone()
            return spec

    def env(base, bank_dim):
        relabel = ConstraintRelabel(torch.randn(4, bank_dim), CosineMargin(torch.nn.Identity()))
        return TransformedEnv(base, Compose(StateLatent(), relabel))

    with pytest.raises(ValueError, match=r"Bounded in \[-1, 1\]"):
        train_reach_avoid(env(WideActions(), 3), CONFIG, tmp_path / "w.pt", progress=False)
