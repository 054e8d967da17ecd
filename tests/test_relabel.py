import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import CosineMargin, FailureProjector
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

CONFIG = RSSMConfig(image_size=32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4)
MARGIN = CosineMargin(torch.nn.Identity())


@pytest.fixture()
def parts():
    torch.manual_seed(0)
    model = RSSMWorldModel(CONFIG)
    starts = model.initial_state(torch.Size([20])).apply(torch.randn_like)
    bank = torch.randn(50, CONFIG.latent_dim)
    return model, starts, bank


def make_env(parts, **kwargs):
    model, starts, bank = parts
    env = LatentImaginationEnv(model, starts, num_envs=4, seed=0)
    relabel = ConstraintRelabel(bank, MARGIN, seed=1, **kwargs)
    return TransformedEnv(env, Compose(StepCounter(max_steps=3), relabel))


def test_env_margins_follow_the_latent_and_the_constraint_of_each_episode(parts):
    env = make_env(parts)
    check_env_specs(env)
    rollout = env.rollout(6, break_when_any_done=False)  # two episodes of 3 steps per env
    constraint = rollout["constraint_latent"]
    torch.testing.assert_close(rollout["margin"], MARGIN(rollout["latent"], constraint))
    torch.testing.assert_close(
        rollout["next", "margin"], MARGIN(rollout["next", "latent"], constraint)
    )
    assert (constraint[:, :3] == constraint[:, :1]).all()  # carried through an episode
    assert not torch.equal(constraint[:, 3], constraint[:, 2])  # redrawn at the next episode
    assert torch.isin(constraint[..., 0], parts[2][:, 0]).all()  # drawn from the bank


def test_a_partial_reset_redraws_only_the_reset_episodes(parts):
    env = make_env(parts)
    td = env.reset()
    before = td["constraint_latent"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(td, set_state=False)["constraint_latent"]
    assert torch.equal(after[[1, 3]], before[[1, 3]])
    assert not torch.equal(after[[0, 2]], before[[0, 2]])


def test_conditioning_representation_is_a_choice(parts):
    projector = FailureProjector(CONFIG.latent_dim, out_dim=5, hidden=(8,))
    env = make_env(parts, condition=projector)
    check_env_specs(env)
    rollout = env.rollout(2)
    assert rollout["constraint"].shape[-1] == 5
    with torch.no_grad():
        torch.testing.assert_close(rollout["constraint"], projector(rollout["constraint_latent"]))


def test_replay_buffer_sampling_relabels_every_transition(parts):
    _, _, bank = parts
    latent, following = torch.randn(32, CONFIG.latent_dim), torch.randn(32, CONFIG.latent_dim)
    data = TensorDict(
        latent=latent, next=TensorDict(latent=following, batch_size=[32]), batch_size=[32]
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(32),
        batch_size=16,
        transform=ConstraintRelabel(bank, MARGIN, seed=0),
    )
    buffer.extend(data)
    first, second = buffer.sample(), buffer.sample()
    for batch in (first, second):
        torch.testing.assert_close(
            batch["margin"], MARGIN(batch["latent"], batch["constraint_latent"])
        )
        torch.testing.assert_close(
            batch["next", "margin"], MARGIN(batch["next", "latent"], batch["constraint_latent"])
        )
        assert torch.equal(batch["next", "constraint"], batch["constraint"])
    assert not torch.equal(first["constraint_latent"], second["constraint_latent"])
    assert "constraint_latent" not in buffer.storage[:].keys()  # stored transitions stay unlabelled


def test_bad_banks_raise():
    with pytest.raises(ValueError, match="shape"):
        ConstraintRelabel(torch.zeros(5), MARGIN)
    with pytest.raises(ValueError, match="NaN"):
        ConstraintRelabel(torch.full((3, 2), float("nan")), MARGIN)


def test_a_missing_latent_key_or_a_wrong_size_is_named_at_construction(parts):
    model, starts, bank = parts
    base = LatentImaginationEnv(model, starts, num_envs=4, seed=0)
    wrong_key = TransformedEnv(base, ConstraintRelabel(bank, MARGIN, latent_key="obs"))
    with pytest.raises(KeyError, match="no 'obs' observation"):
        wrong_key.observation_spec  # noqa: B018 (the specs are built when first read)
    with pytest.raises(KeyError, match="no 'obs' to compute margins"):
        wrong_key.reset()
    wrong_size = TransformedEnv(base, ConstraintRelabel(torch.randn(5, 7), MARGIN))
    with pytest.raises(
        ValueError, match="latents of width 10 against the bank's constraints of width 7"
    ):
        wrong_size.observation_spec  # noqa: B018


def test_a_replay_buffer_batch_without_the_latent_or_a_bad_margin_is_named(parts):
    _, _, bank = parts
    relabel = ConstraintRelabel(bank, MARGIN, latent_key="obs", seed=0)
    batch = TensorDict(latent=torch.randn(6, bank.shape[-1]), batch_size=[6])
    with pytest.raises(KeyError, match="no 'obs' to compute margins"):
        relabel(batch)

    def flat_margin(latent, constraint):
        return (latent * constraint).sum(-1)  # forgot keepdim: [...] instead of [..., 1]

    with pytest.raises(ValueError, match=r"must return \[\.\.\., 1\] margins"):
        ConstraintRelabel(bank, flat_margin, seed=0)(batch.clone())
