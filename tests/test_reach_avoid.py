import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import HardUpdate, SoftUpdate, TD3Loss, ValueEstimators

from anysafe_trl.objectives import DiscountSchedule, ReachAvoidDDPGLoss, ReachAvoidTD0Estimator


def transitions(margin, next_margin, done, terminated):
    column = lambda values, dtype=torch.float32: torch.tensor(values, dtype=dtype).unsqueeze(-1)  # noqa: E731
    step = TensorDict(
        margin=column(next_margin),
        done=column(done, torch.bool),
        terminated=column(terminated, torch.bool),
        batch_size=[len(margin)],
    )
    return TensorDict(margin=column(margin), next=step, batch_size=[len(margin)])


def test_target_formula_on_hand_made_rows():
    estimator = ReachAvoidTD0Estimator(gamma=0.9, value_network=None)
    estimator.set_keys(reward="margin")
    # rows: safe next value, unsafe next value, truncated (bootstraps), terminated (y = l')
    batch = transitions(
        [0.0] * 4, [0.5, 0.5, 0.5, 0.5], [False, False, True, True], [False, False, False, True]
    )
    next_value = torch.tensor([[2.0], [-1.0], [-1.0], [-1.0]])
    target = estimator.value_estimate(batch, next_value=next_value)
    expected = [0.1 * 0.5 + 0.9 * 0.5, 0.1 * 0.5 + 0.9 * -1.0, 0.1 * 0.5 + 0.9 * -1.0, 0.5]
    torch.testing.assert_close(target.squeeze(-1), torch.tensor(expected))


def test_current_margin_variant_reads_the_root():
    estimator = ReachAvoidTD0Estimator(gamma=0.5, value_network=None, next_margin=False)
    estimator.set_keys(reward="margin")
    batch = transitions([0.2], [5.0], [False], [False])
    target = estimator.value_estimate(batch, next_value=torch.tensor([[1.0]]))
    torch.testing.assert_close(target, torch.tensor([[0.5 * 0.2 + 0.5 * 0.2]]))


def test_bad_gamma_raises():
    with pytest.raises(ValueError, match="gamma"):
        ReachAvoidTD0Estimator(gamma=1.0, value_network=None)


def chain_values(margins, gamma):
    """Exact fixed point on a chain 0 -> 1 -> ... -> N-1 (terminal), next-state margins."""
    values = torch.zeros(len(margins) - 1)
    following = None
    for state in reversed(range(len(margins) - 1)):
        margin = margins[state + 1]
        if state + 1 == len(margins) - 1:
            values[state] = margin
        else:
            values[state] = (1 - gamma) * margin + gamma * min(margin, following)
        following = values[state]
    return values


def test_critic_training_converges_to_the_exact_min_over_time_value():
    torch.manual_seed(0)
    margins = [0.9, 0.7, 0.8, -0.3, 0.6, 0.9, 0.4, 1.0]
    gamma, states = 0.8, len(margins) - 1
    eye = torch.eye(len(margins))
    actor = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(len(margins), 1), torch.nn.Tanh()),
        ["observation"],
        ["action"],
    )
    torch.nn.init.zeros_(actor.module[0].weight)
    torch.nn.init.zeros_(actor.module[0].bias)  # a fixed policy, a = 0 everywhere
    critic = ValueOperator(MLP(len(margins) + 1, 1, depth=0), in_keys=["observation", "action"])
    loss = ReachAvoidDDPGLoss(actor, critic, gamma=gamma)
    updater = HardUpdate(loss, value_network_update_interval=200)  # fitted value iteration
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), lr=0.02)
    index = torch.arange(states)
    batch = TensorDict(
        observation=eye[index],
        action=torch.zeros(states, 1),
        next=TensorDict(
            observation=eye[index + 1],
            margin=torch.tensor(margins[1:]).unsqueeze(-1),
            done=(index + 1 == states).unsqueeze(-1),
            terminated=(index + 1 == states).unsqueeze(-1),
            batch_size=[states],
        ),
        batch_size=[states],
    )
    for _ in range(3000):
        value_loss, _ = loss.loss_value(batch.clone())
        optimizer.zero_grad()
        value_loss.backward()
        optimizer.step()
        updater.step()
    with torch.no_grad():
        learned = critic(batch.select("observation", "action").clone())[
            "state_action_value"
        ].squeeze(-1)
    # with a one-hot state and a fixed policy the linear critic can represent the exact values
    torch.testing.assert_close(learned, chain_values(margins, gamma), atol=5e-3, rtol=0)


def test_the_estimator_also_serves_td3():
    actor = TensorDictModule(
        torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()), ["observation"], ["action"]
    )
    critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
    from torchrl.data import Bounded

    loss = TD3Loss(actor, critic, action_spec=Bounded(-1.0, 1.0, (1,)))
    loss.make_value_estimator(ReachAvoidTD0Estimator(gamma=0.9, value_network=None))
    loss.set_keys(reward="margin")
    SoftUpdate(loss, tau=0.01)
    batch = transitions([0.0] * 5, [0.1, 0.2, 0.3, 0.4, 0.5], [False] * 5, [False] * 5)
    batch["observation"] = torch.randn(5, 3)
    batch["action"] = torch.rand(5, 1)
    batch["next", "observation"] = torch.randn(5, 3)
    losses = loss(batch)
    assert torch.isfinite(losses["loss_qvalue"]) and torch.isfinite(losses["loss_actor"])


def test_discount_schedule_warms_up_then_anneals_into_the_loss():
    actor = TensorDictModule(
        torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()), ["observation"], ["action"]
    )
    critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
    loss = ReachAvoidDDPGLoss(actor, critic)
    schedule = DiscountSchedule(loss, initial=0.85, final=0.9999, anneal_steps=10, warmup_steps=3)
    values = [schedule.step() for _ in range(15)]
    assert values[:3] == [0.0, 0.0, 0.0] and values[3] == pytest.approx(0.85)
    assert all(a <= b for a, b in zip(values[3:], values[4:], strict=False))
    assert values[-1] == pytest.approx(
        0.9999
    ) and loss.value_estimator.gamma.item() == pytest.approx(0.9999)
    with pytest.raises(ValueError, match="discounts"):
        DiscountSchedule(loss, initial=0.85, final=1.0)


def test_constraint_conditioned_actor_and_critic_train_on_relabelled_imagination():
    from torchrl.envs import TransformedEnv

    from anysafe_trl.envs import LatentImaginationEnv
    from anysafe_trl.modules import CosineMargin, make_constraint_actor, make_constraint_critic
    from anysafe_trl.transforms import ConstraintRelabel
    from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

    torch.manual_seed(0)
    model = RSSMWorldModel(
        RSSMConfig(image_size=32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4)
    )
    starts = model.initial_state(torch.Size([20])).apply(torch.randn_like)
    env = TransformedEnv(
        LatentImaginationEnv(model, starts, num_envs=8, seed=0),
        ConstraintRelabel(torch.randn(30, 10), CosineMargin(torch.nn.Identity()), seed=0),
    )
    actor = make_constraint_actor(10, 10, 1, hidden=(16, 16), constraint_embed=8)
    critic = make_constraint_critic(10, 10, 1, hidden=(16, 16), constraint_embed=8)
    batch = env.rollout(4, actor).reshape(-1)
    loss = ReachAvoidDDPGLoss(actor, critic, gamma=0.9, delay_actor=True)
    SoftUpdate(loss, tau=0.01)
    losses = loss(batch)
    (losses["loss_actor"] + losses["loss_value"]).backward()
    assert all(p.grad is not None for p in actor.parameters())
    assert all(p.grad is not None for p in critic.parameters())
    with pytest.raises(ValueError, match="equal widths"):
        make_constraint_actor(10, 10, 1, hidden=(16, 8))


def test_make_value_estimator_keeps_the_reach_avoid_target():
    from torchrl.objectives import ValueEstimators
    from torchrl.objectives.value import TD0Estimator

    actor = TensorDictModule(
        torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()), ["observation"], ["action"]
    )
    critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
    loss = ReachAvoidDDPGLoss(actor, critic, gamma=0.5, margin_key="safety_margin")
    # what every torchrl user calls: the estimator stays reach-avoid, with the new discount
    loss.make_value_estimator(gamma=0.99)
    estimator = loss.value_estimator
    assert isinstance(estimator, ReachAvoidTD0Estimator)
    assert estimator.gamma.item() == pytest.approx(0.99)
    assert estimator.tensor_keys.reward == "safety_margin" and estimator.next_margin
    loss.make_value_estimator(next_margin=False)
    assert loss.value_estimator.gamma.item() == pytest.approx(0.99)
    assert not loss.value_estimator.next_margin
    for other in (ValueEstimators.TD0, ValueEstimators.GAE, TD0Estimator):
        with pytest.raises(ValueError, match="sum of margins"):
            loss.make_value_estimator(other, gamma=0.9)
    assert isinstance(loss.value_estimator, ReachAvoidTD0Estimator)


def test_the_default_discount_is_torchrls_and_a_batch_without_a_margin_is_named():
    actor = TensorDictModule(
        torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()), ["observation"], ["action"]
    )
    critic = ValueOperator(MLP(4, 1), in_keys=["observation", "action"])
    loss = ReachAvoidDDPGLoss(actor, critic)
    assert loss.value_estimator.gamma.item() == pytest.approx(0.99)
    batch = TensorDict(
        observation=torch.randn(4, 3),
        action=torch.rand(4, 1),
        next=TensorDict(
            observation=torch.randn(4, 3), done=torch.zeros(4, 1, dtype=torch.bool), batch_size=[4]
        ),
        batch_size=[4],
    )
    with pytest.raises(KeyError, match=r"batch lacks \[\(.*next.*margin.*\)\]"):
        loss(batch)
    with pytest.raises(KeyError, match="observation"):
        loss(batch.exclude("observation").set(("next", "margin"), torch.zeros(4, 1)))


def test_td3_loss_keeps_the_reach_avoid_target_and_hands_back_a_trained_critic():
    from torchrl.data import Bounded
    from torchrl.objectives import SoftUpdate

    from anysafe_trl.objectives import ReachAvoidTD3Loss

    torch.manual_seed(0)
    actor = TensorDictModule(
        torch.nn.Sequential(MLP(3, 1), torch.nn.Tanh()), ["observation"], ["action"]
    )
    critic = ValueOperator(MLP(4, 1, num_cells=[16]), in_keys=["observation", "action"])
    loss = ReachAvoidTD3Loss(actor, critic, action_spec=Bounded(-1, 1, (1,)), gamma=0.5)
    assert isinstance(loss.value_estimator, ReachAvoidTD0Estimator)
    loss.make_value_estimator(gamma=0.9)
    assert isinstance(loss.value_estimator, ReachAvoidTD0Estimator)
    assert loss.value_estimator.gamma.item() == pytest.approx(0.9)
    with pytest.raises(ValueError, match="sum of margins"):
        loss.make_value_estimator(ValueEstimators.TD0)
    updater = SoftUpdate(loss, tau=0.1)
    optimizer = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-2)
    before = {k: v.clone() for k, v in critic.state_dict().items()}
    # Terminal transitions with margin 1: the critics learn Q = 1 everywhere.
    batch = TensorDict(
        observation=torch.randn(64, 3),
        action=torch.rand(64, 1) * 2 - 1,
        next=TensorDict(
            observation=torch.randn(64, 3),
            margin=torch.ones(64, 1),
            done=torch.ones(64, 1, dtype=torch.bool),
            terminated=torch.ones(64, 1, dtype=torch.bool),
            batch_size=[64],
        ),
        batch_size=[64],
    )
    for _ in range(200):
        losses = loss(batch)
        optimizer.zero_grad()
        losses["loss_qvalue"].backward()
        optimizer.step()
        updater.step()
    # The module passed in still holds its initial weights until trained_critic() copies them.
    assert all(torch.equal(before[k], v) for k, v in critic.state_dict().items())
    trained = loss.trained_critic()
    assert trained is critic
    torch.testing.assert_close(
        critic(batch.clone())["state_action_value"], torch.ones(64, 1), atol=0.05, rtol=0
    )


def saturated_actor_batch():
    from anysafe_trl.modules import make_constraint_actor, make_constraint_critic

    sizes = {"hidden": (8,), "constraint_embed": 4}
    actor = make_constraint_actor(3, 3, 1, **sizes)
    critic = make_constraint_critic(3, 3, 1, **sizes)
    with torch.no_grad():
        actor.module.network.body[-1].bias.fill_(30.0)  # tanh is 1.0 in float32 here
    step = TensorDict(
        latent=torch.randn(16, 3),
        constraint=torch.randn(16, 3),
        margin=torch.randn(16, 1),
        done=torch.zeros(16, 1, dtype=torch.bool),
        terminated=torch.zeros(16, 1, dtype=torch.bool),
        batch_size=[16],
    )
    batch = TensorDict(
        latent=torch.randn(16, 3),
        constraint=torch.randn(16, 3),
        action=torch.rand(16, 1) * 2 - 1,
        next=step,
        batch_size=[16],
    )
    return actor, critic, batch


@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_saturation_penalty_gives_a_saturated_actor_back_its_gradient(algorithm):
    from torchrl.data import Bounded

    from anysafe_trl.objectives import ReachAvoidTD3Loss

    actor, critic, batch = saturated_actor_batch()
    if algorithm == "td3":
        loss = ReachAvoidTD3Loss(
            actor, critic, action_spec=Bounded(-1, 1, (1,)), saturation_penalty=1e-3
        )
    else:
        loss = ReachAvoidDDPGLoss(actor, critic, saturation_penalty=1e-3)
    calls = []
    counter = loss.actor_network.register_forward_hook(lambda *args: calls.append(1))
    losses = loss(batch)
    counter.remove()
    assert len(calls) == 2  # the target actor and the actor loss: the penalty adds no pass
    pre_squash = actor(batch.select("latent", "constraint"))["action_pre_squash"]
    torch.testing.assert_close(losses["loss_actor_saturation"], 1e-3 * pre_squash.pow(2).mean())
    params = list(loss.actor_network_params.values(True, True))
    actor_grads = torch.autograd.grad(
        losses["loss_actor"], params, allow_unused=True, retain_graph=True
    )  # the penalty shares the actor loss's actor pass
    assert all(g is None or g.abs().max() == 0 for g in actor_grads)  # -Q has no gradient left
    penalty_grads = torch.autograd.grad(losses["loss_actor_saturation"], params, allow_unused=True)
    bias_grad = penalty_grads[[p.shape for p in params].index(torch.Size([1]))]
    assert bias_grad.item() > 0  # a descent step lowers the output towards tanh's slope


def test_saturation_penalty_is_left_out_by_default_and_checks_its_inputs():
    actor, critic, batch = saturated_actor_batch()
    assert "loss_actor_saturation" not in ReachAvoidDDPGLoss(actor, critic)(batch).keys()
    with pytest.raises(ValueError, match=">= 0"):
        ReachAvoidDDPGLoss(actor, critic, saturation_penalty=-1.0)
    plain = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(6, 1), torch.nn.Tanh()),
        in_keys=["latent", "constraint"],
        out_keys=["action"],
    )
    with pytest.raises(ValueError, match="action_pre_squash"):
        ReachAvoidDDPGLoss(plain, critic, saturation_penalty=1e-3)
