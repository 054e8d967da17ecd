"""ImaginedFallbackValue: the lowest margin along an imagined task step and fallback steps."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from anysafe_trl.modules import ImaginedFallbackValue, LeastRestrictiveFilter, latent_safety_filter


class LineModel:
    """A world model on a line: the action moves the position, the latent is the position."""

    def imagine(self, tensordict, *, sample=True):
        assert not sample  # the check follows the prior mean
        state = tensordict["state"] + tensordict["action"]
        return TensorDict(
            state=state,
            belief=tensordict["belief"],
            latent=state,
            batch_size=tensordict.batch_size,
        )


def constant_policy(push: float) -> TensorDictModule:
    return TensorDictModule(
        lambda z, c: torch.full_like(z, push), ["latent", "constraint"], ["action"]
    )


# Fails at position 2 and beyond: l(z) = 2 - z.
WALL = TensorDictModule(lambda z, c: 2.0 - z, ["latent", "constraint"], ["margin"])


def at(position: float, action: float) -> TensorDict:
    x = torch.tensor([[position]])
    return TensorDict(
        latent=x,
        rssm_state=x,
        rssm_belief=torch.zeros(1, 1),
        action=torch.tensor([[action]]),
        constraint=torch.zeros(1, 1),
        batch_size=[1],
    )


@pytest.mark.parametrize(
    ("fallback", "action", "horizon", "expected"),
    [
        (-1.0, 1.0, 3, 1.0),  # 0 -> 1 -> 0 -> -1: the step toward the wall is the lowest
        (1.0, 1.0, 3, -1.0),  # 0 -> 1 -> 2 -> 3: a fallback that keeps pushing fails
        (1.0, -1.0, 1, 2.0),  # one step: only the task action, never the fallback
        (1.0, -1.0, 2, 2.0),  # 0 -> -1 -> 0: the fallback's step counts from the second
    ],
)
def test_value_is_the_lowest_margin_of_the_task_step_then_the_fallback(
    fallback, action, horizon, expected
):
    value = ImaginedFallbackValue(LineModel(), constant_policy(fallback), WALL, horizon=horizon)
    out = value(at(0.0, action))
    assert out["state_action_value"].item() == expected
    assert out["action"].item() == action  # the input's action is left as it was


def test_current_margin_counts():
    value = ImaginedFallbackValue(LineModel(), constant_policy(-1.0), WALL, horizon=2)
    assert value(at(2.5, -1.0))["state_action_value"].item() == -0.5


def test_filter_with_the_imagined_value_passes_safe_actions_and_replaces_the_rest():
    back = constant_policy(-1.0)
    value = ImaginedFallbackValue(LineModel(), back, WALL, horizon=3)
    task = TensorDictModule(lambda z: torch.ones_like(z), ["latent"], ["action"])
    shield = LeastRestrictiveFilter(task, back, value, threshold=0.0, constraint=torch.zeros(1))
    assert "rssm_state" in shield.in_keys and "rssm_belief" in shield.in_keys
    far, near = at(0.0, 0.0).exclude("action"), at(1.0, 0.0).exclude("action")
    assert shield(far)["action"].item() == 1.0 and not shield(far)["filtered"].item()
    # From 1, the task step reaches the wall (margin 0 <= threshold 0): the fallback takes over.
    assert shield(near)["action"].item() == -1.0 and shield(near)["filtered"].item()


def test_missing_rssm_state_is_named():
    value = ImaginedFallbackValue(LineModel(), constant_policy(-1.0), WALL, horizon=2)
    with pytest.raises(KeyError, match="rssm_state"):
        value(at(0.0, 1.0).exclude("rssm_state"))


def test_horizon_must_be_positive():
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        ImaginedFallbackValue(LineModel(), constant_policy(-1.0), WALL, horizon=0)


def small_filter_parts() -> dict:
    """A tiny world model, its networks and a threshold, as `latent_safety_filter` takes them."""
    from anysafe_trl.calibration import CalibrationResult
    from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
    from anysafe_trl.objectives import SafetyNetworks
    from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

    model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
    sizes = dict(hidden=(16,), constraint_embed=8)
    networks = SafetyNetworks(
        make_constraint_actor(12, 12, 1, **sizes), make_constraint_critic(12, 12, 1, **sizes), {}
    )
    calibration = CalibrationResult.fit(
        torch.linspace(-1, 0, 99), alpha=0.1, eps=0.5, split="demo", projector="none"
    )
    return dict(world_model=model, networks=networks, calibration=calibration)


CONSTRAINT = TensorDict(pixels=torch.zeros(3, 64, 64, dtype=torch.uint8), proprio=torch.zeros(2))


def test_latent_safety_filter_needs_the_projector_for_the_imagined_check():
    parts = small_filter_parts()
    with pytest.raises(ValueError, match="needs the projector"):
        latent_safety_filter(None, CONSTRAINT, imagined_horizon=5, **parts)
    _, shield = latent_safety_filter(
        None, CONSTRAINT, imagined_horizon=5, projector=torch.nn.Identity(), **parts
    )
    assert isinstance(shield.critic, ImaginedFallbackValue) and shield.critic.horizon == 5


def test_latent_safety_filter_imagines_the_fallback_it_executes():
    from anysafe_trl.modules import CriticRefinedActor

    torch.manual_seed(0)
    parts = small_filter_parts()
    model, networks = parts["world_model"], parts["networks"]
    candidates = torch.tensor([[-1.0], [1.0]])
    margin = torch.nn.Linear(12, 8)  # a projector: the margin is the cosine of its outputs
    _, shield = latent_safety_filter(
        None,
        CONSTRAINT,
        imagined_horizon=4,
        projector=margin,
        fallback_candidates=candidates,
        **parts,
    )
    assert isinstance(shield.actor, CriticRefinedActor)
    assert shield.critic.actor is shield.actor
    # The value differs from the one that rolls out the actor alone, which the filter never runs.
    start = model.initial_state([64])
    td = TensorDict(
        latent=torch.randn(64, 12),
        rssm_state=start["state"] + torch.randn(64, 4),
        rssm_belief=start["belief"] + torch.randn(64, 8),
        action=torch.rand(64, 1) * 2 - 1,
        constraint=torch.randn(64, 12),
        batch_size=[64],
    )
    executed = shield.critic(td.clone())["state_action_value"]
    actor_alone = ImaginedFallbackValue(model, networks.actor, shield.critic.margin, horizon=4)(
        td.clone()
    )["state_action_value"]
    assert not torch.allclose(executed, actor_alone)
