import dataclasses

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, StepCounter, Transform
from torchrl.record.loggers import CSVLogger

from anysafe_trl.checkpoints import CheckpointError, load_checkpoint
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import CosineMargin
from anysafe_trl.objectives import (
    ReachAvoidTrainingConfig,
    check_reach_avoid_batch,
    load_safety_networks,
    train_reach_avoid,
)
from anysafe_trl.objectives.safety_networks import CHECKPOINT_KIND
from anysafe_trl.resumable_training import ResumableTraining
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
        LatentImaginationEnv(model, starts, num_envs=8, seed=0),
        Compose(StepCounter(max_steps=4), relabel),
    )


def test_training_writes_networks_that_reload_and_logs_to_a_torchrl_logger(tmp_path):
    logger = CSVLogger("f", log_dir=str(tmp_path))
    networks = train_reach_avoid(
        imagination_env(),
        CONFIG,
        tmp_path / "f.pt",
        logger=logger,
        metadata={"variant": "demo"},
        progress=False,
    )
    loaded = load_safety_networks(tmp_path / "f.pt")
    td = imagination_env().reset()
    torch.testing.assert_close(networks.value(td), loaded.value(td))
    assert loaded.metadata == {"variant": "demo"}
    logged = {path.stem for path in (tmp_path / "f" / "scalars").rglob("*.csv")}
    assert {"value_mean", "gamma", "loss_value"} <= logged


def interrupted_at_second_checkpoint(config, path, monkeypatch):
    saves = []
    original = ResumableTraining.save

    def save_then_stop(self, **values):
        original(self, **values)
        saves.append(self.step)
        if len(saves) == 2:
            raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(ResumableTraining, "save", save_then_stop)
        with pytest.raises(KeyboardInterrupt):
            train_reach_avoid(imagination_env(), config, path, progress=False)
    return saves


def test_an_interrupted_run_resumes_and_a_finished_one_returns_at_once(tmp_path, monkeypatch):
    full = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "full.pt", progress=False)
    assert interrupted_at_second_checkpoint(CONFIG, tmp_path / "cut.pt", monkeypatch) == [10, 20]
    with pytest.raises(CheckpointError, match="partial"):
        load_safety_networks(tmp_path / "cut.pt")
    resumed = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "cut.pt", progress=False)
    assert load_checkpoint(tmp_path / "cut.pt", CHECKPOINT_KIND)["step"] == CONFIG.updates
    td = imagination_env().reset()
    assert torch.isfinite(resumed.value(td)).all()
    again = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "full.pt", progress=False)
    torch.testing.assert_close(again.value(td), full.value(td))
    other = dataclasses.replace(CONFIG, tau=0.1)
    with pytest.raises(CheckpointError, match="tau"):
        train_reach_avoid(imagination_env(), other, tmp_path / "full.pt", progress=False)


@pytest.mark.parametrize(("exact", "buffer_size"), [(True, 1000), (True, 40), (False, 1000)])
def test_an_exact_resume_matches_the_uninterrupted_run_bit_for_bit(
    tmp_path, monkeypatch, exact, buffer_size
):
    # A 40-transition buffer has wrapped round by the interruption (32 are collected per batch).
    config = dataclasses.replace(CONFIG, exact_resume=exact, buffer_size=buffer_size)
    full = train_reach_avoid(imagination_env(), config, tmp_path / "full.pt", progress=False)
    assert interrupted_at_second_checkpoint(config, tmp_path / "cut.pt", monkeypatch) == [10, 20]
    resumed = train_reach_avoid(imagination_env(), config, tmp_path / "cut.pt", progress=False)
    states = [
        (a, b)
        for one, other in ((full.actor, resumed.actor), (full.critic, resumed.critic))
        for a, b in zip(one.state_dict().values(), other.state_dict().values(), strict=True)
    ]
    # Without the buffer and the collector's state a resumed run drifts: the test can fail.
    assert all(torch.equal(a, b) for a, b in states) == exact
    if exact:  # the whole checkpoint too: buffer, trajectory ids, generators
        assert (tmp_path / "full.pt").read_bytes() == (tmp_path / "cut.pt").read_bytes()


def test_an_exact_resume_needs_checkpoints_between_batches():
    with pytest.raises(ValueError, match="multiple of updates_per_batch"):
        dataclasses.replace(CONFIG, exact_resume=True, checkpoint_every=15)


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
    from anysafe_trl.tasks.dubins import DubinsCarEnv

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


class ScaledMargin(torch.nn.Module):
    """A cosine margin with one parameter, to change the margin without changing its code."""

    def __init__(self, scale):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(float(scale)))

    def forward(self, latent, constraint):
        return self.scale * CosineMargin(torch.nn.Identity())(latent, constraint)


def test_a_changed_margin_or_bank_is_refused_not_reused(tmp_path):
    path = tmp_path / "f.pt"
    train_reach_avoid(imagination_env(ScaledMargin(1.0)), CONFIG, path, progress=False)
    # The same margin and bank: the finished run is returned at once.
    train_reach_avoid(imagination_env(ScaledMargin(1.0)), CONFIG, path, progress=False)
    with pytest.raises(CheckpointError, match="inputs"):
        train_reach_avoid(imagination_env(ScaledMargin(0.5)), CONFIG, path, progress=False)
    other_bank = imagination_env(ScaledMargin(1.0))
    other_bank.transform[-1].bank.add_(0.01)
    with pytest.raises(CheckpointError, match="inputs"):
        train_reach_avoid(other_bank, CONFIG, path, progress=False)
    relabel = ConstraintRelabel(torch.randn(5, 10), CosineMargin(torch.nn.Identity()), seed=0)
    with pytest.raises(CheckpointError, match="inputs"):
        train_reach_avoid(
            imagination_env(ScaledMargin(1.0)),
            CONFIG,
            path,
            replay_transform=relabel,
            progress=False,
        )


def user_networks(hidden=16):
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MLP, ValueOperator

    actor = TensorDictModule(
        torch.nn.Sequential(MLP(20, 1, num_cells=[hidden]), torch.nn.Tanh()),
        in_keys=["latent_and_constraint"],
        out_keys=["action"],
    )
    critic = ValueOperator(
        MLP(21, 1, num_cells=[hidden]), in_keys=["latent_and_constraint", "action"]
    )
    return actor, critic


class Concatenate(Transform):
    """Writes latent and constraint side by side, the input of the user's own networks."""

    def __init__(self):
        super().__init__(in_keys=["latent", "constraint"], out_keys=["latent_and_constraint"])

    def _call(self, td):
        return td.set("latent_and_constraint", torch.cat((td["latent"], td["constraint"]), -1))

    def _reset(self, td, td_reset):
        return self._call(td_reset)

    def transform_observation_spec(self, spec):
        from torchrl.data import Unbounded

        spec["latent_and_constraint"] = Unbounded((*spec.shape, 20), device=spec.device)
        return spec


@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_user_built_networks_train_with_ddpg_or_td3_and_come_back_trained(tmp_path, algorithm):
    env = imagination_env()
    env.append_transform(Concatenate())
    actor, critic = user_networks()
    untrained = {k: v.clone() for k, v in critic.state_dict().items()}
    config = dataclasses.replace(CONFIG, algorithm=algorithm)
    networks = train_reach_avoid(
        env, config, tmp_path / "f.pt", actor=actor, critic=critic, progress=False
    )
    assert networks.actor is actor and networks.critic is critic
    changed = [not torch.equal(untrained[k], v) for k, v in critic.state_dict().items()]
    assert all(changed)  # the weights the filter reads are the trained ones, with no copying
    with pytest.raises(CheckpointError, match="networks of your own"):
        load_safety_networks(tmp_path / "f.pt")
    fresh_actor, fresh_critic = user_networks()
    loaded = load_safety_networks(tmp_path / "f.pt", actor=fresh_actor, critic=fresh_critic)
    td = env.reset()
    torch.testing.assert_close(loaded.value(td), networks.value(td))
    # Networks of another architecture are refused.
    with pytest.raises(CheckpointError, match="networks"):
        train_reach_avoid(
            env,
            config,
            tmp_path / "f.pt",
            actor=user_networks(8)[0],
            critic=user_networks(8)[1],
            progress=False,
        )
    with pytest.raises(ValueError, match="both actor and critic"):
        train_reach_avoid(env, config, tmp_path / "g.pt", actor=actor, progress=False)


def test_td3_keeps_the_actor_still_between_its_delayed_updates(tmp_path):
    from anysafe_trl.objectives.reach_avoid_training import _actor_step_due

    config = dataclasses.replace(CONFIG, algorithm="td3", td3_policy_delay=2, warmup_updates=2)
    assert [_actor_step_due(config, i) for i in range(6)] == [
        False,
        False,
        False,
        True,
        False,
        True,
    ]
    ddpg = dataclasses.replace(CONFIG, warmup_updates=1)
    assert [_actor_step_due(ddpg, i) for i in range(3)] == [False, True, True]


def test_a_replay_transform_that_breaks_the_batch_is_caught_on_the_sample(tmp_path):
    class DropMargin(Transform):
        def forward(self, td):
            return td.exclude(("next", "margin"))

    with pytest.raises(KeyError, match="margin"):
        train_reach_avoid(
            imagination_env(),
            CONFIG,
            tmp_path / "d.pt",
            replay_transform=DropMargin(),
            progress=False,
        )


def test_the_saturation_penalty_trains_a_saturated_actor_back_into_range(tmp_path):
    from anysafe_trl.modules import make_constraint_actor, make_constraint_critic

    def saturated_networks():
        torch.manual_seed(0)
        sizes = {"hidden": (16, 16), "constraint_embed": 8}
        actor = make_constraint_actor(10, 10, 1, **sizes)
        with torch.no_grad():
            actor.module.network.body[-1].bias.fill_(30.0)  # tanh is 1.0 in float32 here
        return actor, make_constraint_critic(10, 10, 1, **sizes)

    states = imagination_env().reset()
    pre_squash = {}
    for penalty in (0.0, 1.0):
        actor, critic = saturated_networks()
        config = dataclasses.replace(CONFIG, actor_lr=0.05, saturation_penalty=penalty)
        path = tmp_path / f"penalty-{penalty}.pt"
        train_reach_avoid(
            imagination_env(), config, path, actor=actor, critic=critic, progress=False
        )
        pre_squash[penalty] = actor(states.clone())["action_pre_squash"]
    assert pre_squash[0.0].min() > 29  # -Q alone has no gradient at a saturated tanh
    assert pre_squash[1.0].max() < pre_squash[0.0].min() - 1


def test_a_saturation_penalty_needs_an_actor_that_writes_its_pre_squash_output(tmp_path):
    env = imagination_env()
    env.append_transform(Concatenate())
    actor, critic = user_networks()
    config = dataclasses.replace(CONFIG, saturation_penalty=1e-3)
    with pytest.raises(ValueError, match="action_pre_squash"):
        train_reach_avoid(
            env, config, tmp_path / "f.pt", actor=actor, critic=critic, progress=False
        )


@pytest.mark.parametrize("compiles", [True, False])
def test_compile_runs_the_compiled_loss_or_falls_back_to_eager_with_a_warning(
    tmp_path, monkeypatch, compiles
):
    import warnings

    from anysafe_trl.objectives import reach_avoid_training as training

    calls = []

    def fake_compile(loss):
        def compiled(batch):
            calls.append(len(calls))
            if not compiles:
                raise RuntimeError("inductor: no C compiler found\nmore detail")
            return loss(batch)

        return compiled

    monkeypatch.setattr(training.torch, "compile", fake_compile)
    config = dataclasses.replace(CONFIG, compile=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        networks = train_reach_avoid(imagination_env(), config, tmp_path / "c.pt", progress=False)
    notices = [w for w in caught if "torch.compile" in str(w.message)]
    eager = train_reach_avoid(imagination_env(), CONFIG, tmp_path / "e.pt", progress=False)
    td = imagination_env().reset()
    torch.testing.assert_close(networks.value(td), eager.value(td))  # the same training
    if compiles:
        assert len(calls) == CONFIG.updates and not notices
    else:
        assert len(calls) == 1  # tried once, then eager for the rest
        assert len(notices) == 1 and "no C compiler found); training runs the loss eagerly" in str(
            notices[0].message
        )
