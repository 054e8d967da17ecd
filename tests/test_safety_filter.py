import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from anysafe_trl.modules import LeastRestrictiveFilter
from anysafe_trl.tasks.dubins import (
    AvoidGrid,
    DubinsAvoidSet,
    DubinsCarEnv,
    PursuitPolicy,
    sample_safe_starts,
)
from anysafe_trl.tasks.point_mass import render_point_mass
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel


def constant(value, in_keys):
    return TensorDictModule(
        lambda *inputs: torch.full((*inputs[0].shape[:-1], 1), value), in_keys, ["action"]
    )


def threshold_critic():
    """Q(z, a; c) = z[0] + a: the task's action 0.5 is safe iff z[0] > -0.5 (threshold 0)."""
    return TensorDictModule(
        lambda z, a, c: z[..., :1] + a, ["latent", "action", "constraint"], ["state_action_value"]
    )


def make_filter(**kwargs):
    return LeastRestrictiveFilter(
        constant(0.5, ["latent"]),
        constant(-1.0, ["latent", "constraint"]),
        threshold_critic(),
        threshold=0.0,
        **kwargs,
    )


def test_filter_passes_safe_task_actions_and_overrides_unsafe_ones():
    shield = make_filter(constraint=torch.zeros(3))
    td = TensorDict(latent=torch.tensor([[1.0], [-0.4], [-0.6], [-2.0]]), batch_size=[4])
    out = shield(td)
    assert out["action"].squeeze(-1).tolist() == [0.5, 0.5, -1.0, -1.0]
    assert out["task_action"].squeeze(-1).tolist() == [0.5] * 4
    assert out["filtered"].squeeze(-1).tolist() == [False, False, True, True]
    torch.testing.assert_close(out["safety_value"], td["latent"] + 0.5)


def test_filter_takes_a_calibration_result_as_its_threshold():
    from anysafe_trl.calibration import CalibrationResult

    result = CalibrationResult(-0.25, 0.1, 0.5, 100, "calibration", "p.pt")
    shield = LeastRestrictiveFilter(
        constant(0.5, ["latent"]),
        constant(-1.0, ["latent", "constraint"]),
        threshold_critic(),
        threshold=result,
    )
    assert shield.threshold == -0.25
    # Q = z[0] + 0.5 is above -0.25 for z[0] = -0.7 only by the calibrated threshold.
    out = shield(
        TensorDict(
            latent=torch.tensor([[-0.7], [-0.8]]), constraint=torch.zeros(2, 1), batch_size=[2]
        )
    )
    assert out["filtered"].squeeze(-1).tolist() == [False, True]


def test_filter_switch_margin_makes_it_more_cautious():
    td = TensorDict(latent=torch.tensor([[-0.4]]), batch_size=[1])
    assert not make_filter(constraint=torch.zeros(3))(td.clone())["filtered"].item()
    assert make_filter(constraint=torch.zeros(3), switch_margin=0.2)(td.clone())["filtered"].item()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_filter_fails_safe_on_non_finite_values(bad):
    td = TensorDict(latent=torch.tensor([[bad], [1.0]]), batch_size=[2])
    out = make_filter(constraint=torch.zeros(3))(td)
    assert out["filtered"].squeeze(-1).tolist() == [True, False]
    assert out["action"][0].item() == -1.0


def test_filter_never_executes_a_non_finite_fallback_action():
    # A fallback that follows its latent: a NaN latent gives a NaN action.
    follow = TensorDictModule(lambda z, c: z[..., :2], ["latent", "constraint"], ["action"])
    task = TensorDictModule(lambda z: torch.ones(*z.shape[:-1], 2), ["latent"], ["action"])
    critic = TensorDictModule(
        lambda z, a, c: z[..., :1], ["latent", "action", "constraint"], ["state_action_value"]
    )
    latent = torch.tensor([[float("nan"), 0.3], [-1.0, -0.5], [2.0, 2.0]])
    td = TensorDict(latent=latent, batch_size=[3])
    shield = LeastRestrictiveFilter(task, follow, critic, threshold=0.0, constraint=torch.zeros(1))
    out = shield(td.clone())
    assert out["filtered"].squeeze(-1).tolist() == [True, True, False]
    assert out["action"].tolist() == [[0.0, 0.0], [-1.0, -0.5], [1.0, 1.0]]
    braking = LeastRestrictiveFilter(
        task,
        follow,
        critic,
        threshold=0.0,
        constraint=torch.zeros(1),
        stop_action=torch.tensor([-1.0, 0.0]),
    )
    assert braking(td.clone())["action"][0].tolist() == [-1.0, 0.0]
    with pytest.raises(ValueError, match="stop_action"):
        LeastRestrictiveFilter(
            task, follow, critic, threshold=0.0, stop_action=torch.tensor([float("nan")])
        )


def test_filter_reads_per_env_constraints_or_the_input_and_says_what_is_missing():
    per_env = make_filter(constraint=torch.zeros(2, 3))
    out = per_env(TensorDict(latent=torch.ones(2, 1), batch_size=[2]))
    assert out["constraint"].shape == (2, 3)
    with pytest.raises(ValueError, match="does not fit a batch"):
        per_env(TensorDict(latent=torch.ones(5, 1), batch_size=[5]))
    from_input = make_filter()
    with pytest.raises(KeyError, match="constraint"):
        from_input(TensorDict(latent=torch.ones(2, 1), batch_size=[2]))
    given = TensorDict(latent=torch.ones(2, 1), constraint=torch.zeros(2, 3), batch_size=[2])
    assert from_input(given)["action"].squeeze(-1).tolist() == [0.5, 0.5]


def test_a_collector_records_the_executed_action():
    from torchrl.collectors import Collector

    env = DubinsCarEnv(num_envs=3, from_pixels=False, seed=0)
    critic = TensorDictModule(
        lambda state, a, c: -torch.ones(*state.shape[:-1], 1),
        ["state", "action", "constraint"],
        ["state_action_value"],
    )
    shield = LeastRestrictiveFilter(
        constant(0.5, ["state"]),
        constant(-1.0, ["state", "constraint"]),
        critic,
        threshold=0.0,
        constraint=torch.zeros(1),
    )
    collector = Collector(
        env, shield, frames_per_batch=6, total_frames=6, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert (batch["action"] == -1.0).all() and (batch["task_action"] == 0.5).all()


@pytest.fixture()
def model():
    torch.manual_seed(0)
    return RSSMWorldModel(
        RSSMConfig(image_size=32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4)
    )


def test_latent_tracker_matches_observe_on_the_same_episode(model):
    env = TransformedEnv(DubinsCarEnv(num_envs=2, image_size=32, seed=3), LatentTracker(model))
    check_env_specs(env)
    generator = torch.Generator().manual_seed(0)

    def random_policy(td):
        return td.set("action", torch.rand(2, 1, generator=generator) * 2 - 1)

    rollout = env.rollout(6, random_policy, break_when_any_done=False)
    pixels = torch.cat((rollout["pixels"][:, :1], rollout["next", "pixels"]), 1)
    proprio = torch.cat((rollout["proprio"][:, :1], rollout["next", "proprio"]), 1)
    prev_action = torch.cat((torch.zeros(2, 1, 1), rollout["action"]), 1)
    window = TensorDict(pixels=pixels, proprio=proprio, prev_action=prev_action, batch_size=[2, 7])
    expected = model.observe(window, sample=False)["latent"]
    tracked = torch.cat((rollout["latent"][:, :1], rollout["next", "latent"]), 1)
    torch.testing.assert_close(tracked, expected)


def test_latent_tracker_restarts_only_the_episodes_that_reset(model):
    env = TransformedEnv(DubinsCarEnv(num_envs=2, image_size=32, seed=3), LatentTracker(model))
    td = env.reset()
    td = env.step(td.set("action", torch.ones(2, 1)))["next"]
    before = td["latent"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td, set_state=False)
    torch.testing.assert_close(after["latent"][1], before[1])
    single = model.encode_single(after.select("pixels", "proprio")[:1])["latent"]
    torch.testing.assert_close(after["latent"][:1], single)


class DotEnv(EnvBase):
    """A pixel env whose reset can start from given positions (the guide's pattern)."""

    _supports_set_state = True

    def __init__(self, num_envs, state_in_state_spec=True):
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        shape = self.batch_size
        position = Bounded(-1.0, 1.0, (*shape, 2))
        pixels = Bounded(0, 255, (*shape, 3, 32, 32), dtype=torch.uint8)
        self.observation_spec = Composite(pixels=pixels, position=position, shape=shape)
        if state_in_state_spec:
            self.state_spec = Composite(position=position.clone(), shape=shape)
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 2))
        self.reward_spec = Composite(shape=shape)
        flag = Categorical(2, (*shape, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), shape=shape)

    def _set_seed(self, seed):
        pass

    def _observe(self, position):
        pixels = render_point_mass(position, 32)
        return TensorDict(pixels=pixels, position=position, batch_size=self.batch_size)

    def _reset(self, tensordict, set_state=False, **kwargs):
        return self._observe(
            tensordict["position"] if set_state else torch.zeros(*self.batch_size, 2)
        )

    def _step(self, tensordict):
        moved = self._observe((tensordict["position"] + 0.1 * tensordict["action"]).clamp(-1, 1))
        moved["done"] = moved["terminated"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return moved


def test_latent_tracker_rolls_a_set_state_env_out_from_given_states():
    model = RSSMWorldModel(
        RSSMConfig(
            32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4, action_dim=2, proprio_dim=0
        )
    )
    env = TransformedEnv(DotEnv(3), LatentTracker(model))
    starts = TensorDict(
        position=torch.tensor([[0.5, 0.5], [-0.4, 0.2], [0.0, -0.8]]), batch_size=[3]
    )
    rollout = env.rollout(4, tensordict=starts.clone(), set_state=True)
    torch.testing.assert_close(rollout["position"][:, 0], starts["position"])
    first = model.encode_single(
        TensorDict(pixels=render_point_mass(starts["position"], 32), batch_size=[3])
    )
    torch.testing.assert_close(rollout["latent"][:, 0], first["latent"])
    # Declared as an observation alone, the state is dropped before the base env's reset.
    plain = TransformedEnv(DotEnv(3, state_in_state_spec=False), LatentTracker(model))
    with pytest.raises(KeyError, match="position"):
        plain.rollout(4, tensordict=starts.clone(), set_state=True)


def test_pursuit_policy_drives_into_its_disk_and_safe_starts_are_safe():
    from anysafe_trl.tasks.dubins import check_rollouts

    truth = DubinsAvoidSet.solve(0.5, grid=AvoidGrid(extent=3.2, num_xy=65, num_theta=32))
    centres = torch.rand(16, 2, generator=torch.Generator().manual_seed(1)) - 0.5
    generator = torch.Generator().manual_seed(0)
    starts = sample_safe_starts(truth, centres, facing=0.3, generator=generator)
    assert truth.is_safe(starts, centres).all()
    bearing = torch.atan2(*(centres - starts[:, :2]).flip(-1).unbind(-1))
    assert (
        torch.remainder(bearing - starts[:, 2] + torch.pi, 2 * torch.pi) - torch.pi
    ).abs().max() <= 0.3
    env = DubinsCarEnv(num_envs=16, from_pixels=False)
    results = check_rollouts(env, PursuitPolicy(centres), starts, centres, eps=0.5)
    assert results["failed"].all()
    with pytest.raises(ValueError, match="targets"):
        PursuitPolicy(torch.zeros(3))
