import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from anysafe_trl.modules import CriticRefinedActor, LeastRestrictiveFilter
from anysafe_trl.modules.conditioned import make_constraint_actor, make_constraint_critic

TURNS = torch.linspace(-1.0, 1.0, 5)[:, None]


def half_turn():
    return TensorDictModule(
        lambda z, c: torch.full((*z.shape[:-1], 1), 0.5), ["latent", "constraint"], ["action"]
    )


def peaked_critic():
    """Q(z, a; c) = -(a - z[0])^2: the best action is the latent's first entry."""
    return TensorDictModule(
        lambda z, a, c: -((a - z[..., :1]) ** 2),
        ["latent", "action", "constraint"],
        ["state_action_value"],
    )


def inputs(*first_entries):
    latent = torch.tensor(first_entries)[:, None]
    return TensorDict(
        latent=latent, constraint=torch.zeros(len(latent), 2), batch_size=[len(latent)]
    )


def test_it_takes_the_candidate_the_critic_values_most_and_keeps_the_actor_when_it_is_best():
    refined = CriticRefinedActor(half_turn(), peaked_critic(), TURNS)
    out = refined(inputs(-0.9, 1.2, 0.5, 0.3))
    # -0.9 -> candidate -1; 1.2 -> candidate 1; 0.5 is the actor's own action (and a candidate:
    # the tie keeps the actor's); 0.3 is nearer the actor's 0.5 than any candidate.
    assert out["action"].squeeze(-1).tolist() == [-1.0, 1.0, 0.5, 0.5]


def test_it_never_picks_an_action_whose_value_is_not_finite():
    # The critic is NaN at the actor's action 0.5, which would otherwise be the best.
    critic = TensorDictModule(
        lambda z, a, c: torch.where(a == 0.5, float("nan"), -((a - z[..., :1]) ** 2)),
        ["latent", "action", "constraint"],
        ["state_action_value"],
    )
    refined = CriticRefinedActor(half_turn(), critic, torch.tensor([[-1.0], [0.0]]))
    assert refined(inputs(0.4))["action"].item() == 0.0
    # Every value NaN: the actor's action is kept.
    all_nan = TensorDictModule(
        lambda z, a, c: a * float("nan"),
        ["latent", "action", "constraint"],
        ["state_action_value"],
    )
    assert CriticRefinedActor(half_turn(), all_nan, TURNS)(inputs(0.0))["action"].item() == 0.5


def test_it_works_on_batches_of_any_shape_with_trained_style_networks():
    torch.manual_seed(0)
    actor = make_constraint_actor(3, 3, 2, hidden=(8,), constraint_embed=4)
    critic = make_constraint_critic(3, 3, 2, hidden=(8,), constraint_embed=4)
    candidates = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [1.0, -1.0]])
    refined = CriticRefinedActor(actor, critic, candidates)
    td = TensorDict(latent=torch.randn(2, 4, 3), constraint=torch.randn(2, 4, 3), batch_size=[2, 4])
    action = refined(td.clone())["action"]
    assert action.shape == (2, 4, 2)
    own = actor(td.clone())["action"]
    tried = torch.cat((own[None], candidates[:, None, None].expand(-1, 2, 4, -1)))
    values = torch.stack([critic(td.clone().set("action", a))["state_action_value"] for a in tried])
    expected = tried.gather(0, values.argmax(0, keepdim=True).expand(1, 2, 4, 2))[0]
    torch.testing.assert_close(action, expected)
    assert refined.in_keys == ["constraint", "latent"]


def test_it_takes_the_actor_s_place_in_a_filter():
    task = TensorDictModule(lambda z: torch.zeros(*z.shape[:-1], 1), ["latent"], ["action"])
    critic = peaked_critic()  # the task action 0 is unsafe (value below -0.5) for |z[0]| > 0.71
    refined = CriticRefinedActor(half_turn(), critic, TURNS)
    shield = LeastRestrictiveFilter(task, refined, critic, threshold=-0.5)
    out = shield(inputs(-1.0, 0.2, 1.0))
    assert out["filtered"].squeeze(-1).tolist() == [True, False, True]
    assert out["action"].squeeze(-1).tolist() == [-1.0, 0.0, 1.0]


@pytest.mark.parametrize(
    ("candidates", "match"),
    [
        (torch.zeros(3), "K, action_dim"),
        (torch.zeros(0, 1), "K >= 1"),
        (torch.tensor([[float("nan")]]), "finite"),
    ],
)
def test_bad_candidates_are_refused_by_name(candidates, match):
    with pytest.raises(ValueError, match=match):
        CriticRefinedActor(half_turn(), peaked_critic(), candidates)


def test_candidates_of_the_wrong_action_size_are_refused_at_the_first_call():
    refined = CriticRefinedActor(half_turn(), peaked_critic(), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="1 entries, the candidates 3"):
        refined(inputs(0.0))
