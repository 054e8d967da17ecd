import math

import pytest
import torch
from tensordict import TensorDict

from anysafe_trl.calibration import conformal_rank, conformal_threshold, failure_pair_scores
from anysafe_trl.modules import CosineMargin


@pytest.mark.parametrize(
    "n, alpha, rank", [(99, 0.1, 90), (100, 0.1, 91), (3000, 0.005, 2986), (19, 0.05, 19)]
)
def test_rank_is_the_finite_sample_one(n, alpha, rank):
    assert conformal_rank(n, alpha) == rank == math.ceil((1 - alpha) * (n + 1) - 1e-9)


def test_threshold_is_the_kth_smallest_score_whatever_the_order():
    scores = torch.randperm(99).float()  # 0 .. 98 shuffled
    assert conformal_threshold(scores, 0.1).item() == 89.0


def test_coverage_holds_for_exchangeable_scores():
    generator = torch.Generator().manual_seed(0)
    n, alpha, trials = 49, 0.2, 4000
    scores = torch.rand(trials, n + 1, generator=generator)
    thresholds = torch.stack([conformal_threshold(row[:n], alpha) for row in scores])
    coverage = (scores[:, n] <= thresholds).float().mean().item()
    expected = conformal_rank(n, alpha) / (n + 1)  # exactly 0.8 for continuous scores
    assert coverage == pytest.approx(
        expected, abs=3 * math.sqrt(expected * (1 - expected) / trials)
    )
    assert expected >= 1 - alpha


@pytest.mark.parametrize(
    "scores, alpha, message",
    [
        (torch.rand(10), 0.05, "too few"),
        (torch.rand(10), 0.0, "alpha"),
        (torch.rand(10), 1.0, "alpha"),
        (torch.rand(2, 5), 0.5, "1-D"),
        (torch.tensor([]), 0.5, "no scores"),
        (torch.tensor([0.1, float("nan")]), 0.5, "NaN"),
    ],
)
def test_bad_input_raises(scores, alpha, message):
    with pytest.raises(ValueError, match=message):
        conformal_threshold(scores, alpha)


def test_alpha_may_be_a_one_element_tensor_and_anything_else_is_named():
    scores = torch.arange(99.0)
    assert conformal_threshold(scores, torch.tensor(0.1)) == conformal_threshold(scores, 0.1)
    with pytest.raises(ValueError, match=r"one number, got a tensor of shape \(2,\)"):
        conformal_threshold(scores, torch.tensor([0.1, 0.2]))
    with pytest.raises(TypeError, match="must be a number, got str"):
        conformal_threshold(scores, "0.1")


def test_threshold_is_the_brute_force_order_statistic_and_numpys_inverted_cdf():
    import numpy as np

    generator = torch.Generator().manual_seed(0)
    for n, alpha in [(50, 0.1), (200, 0.05), (37, 0.3)]:
        scores = torch.randn(n, generator=generator, dtype=torch.float64)
        k = math.ceil((1 - alpha) * (n + 1))
        assert conformal_threshold(scores, alpha).item() == sorted(scores.tolist())[k - 1]
        with_infinity = np.append(scores.numpy(), np.inf)  # the standard split-conformal form
        expected = np.quantile(
            with_infinity, (1 - alpha) * (n + 1) / (n + 1), method="inverted_cdf"
        )
        assert conformal_threshold(scores, alpha).item() == expected


def test_threshold_runs_on_the_scores_device():
    scores = torch.arange(1.0, 100.0)
    assert conformal_threshold(scores, 0.1).device == scores.device


def _episode_rows(num_episodes: int, frames: int, seed: int = 1):
    """Rows of ``num_episodes`` episodes; the latent is the position, tagged with its row index."""
    from tensordict import TensorDict

    count = num_episodes * frames
    state = torch.rand(count, 3, generator=torch.Generator().manual_seed(seed))
    latent = torch.cat((state[:, :2], torch.arange(count, dtype=torch.float32)[:, None]), -1)
    episode = torch.arange(num_episodes).repeat_interleave(frames)
    return TensorDict(latent=latent, state=state, episode=episode, batch_size=[count])


def test_similar_pairs_are_similar_disjoint_and_use_one_image_per_episode():
    from anysafe_trl.calibration import similar_pair_scores
    from anysafe_trl.modules import CosineMargin
    from anysafe_trl.tasks.dubins import dubins_positions_within

    rows = _episode_rows(num_episodes=600, frames=5)
    recorded = []

    def recording_margin(latent, constraint):
        recorded.append((latent, constraint))
        return CosineMargin(torch.nn.Identity())(latent[:, :2], constraint[:, :2])

    near = {"similar": dubins_positions_within(0.2), "label_key": "state"}
    scores = similar_pair_scores(rows, recording_margin, eps=0.2, num_pairs=150, seed=0, **near)
    [(states, constraints)] = recorded
    assert scores.shape == (150,)
    assert ((states[:, :2] - constraints[:, :2]).norm(dim=-1) < 0.2).all()
    used = torch.cat((states[:, 2], constraints[:, 2])).long()
    assert used.unique().numel() == 300  # no image twice
    assert rows["episode"][used].unique().numel() == 300  # no episode twice
    again = similar_pair_scores(rows, recording_margin, eps=0.2, num_pairs=150, seed=0, **near)
    torch.testing.assert_close(scores, again)
    # Without a grouping every row is its own image: frames of one episode may then pair up.
    similar_pair_scores(rows, recording_margin, eps=0.2, num_pairs=400, group_key=None, **near)
    states, constraints = recorded[-1]
    assert torch.cat((states[:, 2], constraints[:, 2])).unique().numel() == 800
    with pytest.raises(RuntimeError, match="600 groups give only"):
        similar_pair_scores(rows, recording_margin, eps=0.2, num_pairs=301, **near)
    with pytest.raises(KeyError, match="'episode'"):
        similar_pair_scores(
            rows.exclude("episode"), recording_margin, eps=0.2, num_pairs=10, **near
        )
    with pytest.raises(KeyError, match="label"):
        similar_pair_scores(
            rows, CosineMargin(torch.nn.Identity()), eps=0.2, num_pairs=10, similar=near["similar"]
        )


def test_similar_pairs_encode_only_the_chosen_rows_when_given_an_encoder():
    from anysafe_trl.calibration import similar_pair_scores
    from anysafe_trl.modules import CosineMargin
    from anysafe_trl.tasks.dubins import dubins_positions_within

    rows = _episode_rows(num_episodes=600, frames=5)
    margin = CosineMargin(torch.nn.Identity())
    settings = {"eps": 0.2, "num_pairs": 150, "seed": 3, "label_key": "state"}
    settings["similar"] = dubins_positions_within(0.2)
    encoded = []

    def encode(chosen):
        encoded.append(chosen.shape[0])
        return chosen["latent"]

    from_latents = similar_pair_scores(rows, margin, **settings)
    rows["row"] = torch.arange(rows.shape[0])
    lazily = similar_pair_scores(
        rows.exclude("latent"),
        margin,
        encode=lambda chosen: encode(rows[chosen["row"]]),
        **settings,
    )
    torch.testing.assert_close(lazily, from_latents)
    assert encoded == [300]  # one call, for the 150 states and their 150 constraints
    with pytest.raises(KeyError, match="latent"):
        similar_pair_scores(rows.exclude("latent"), margin, **settings)


def test_similar_pairs_take_their_constraints_from_the_allowed_rows():
    from anysafe_trl.calibration import similar_pair_scores
    from anysafe_trl.tasks.dubins import dubins_positions_within

    rows = _episode_rows(num_episodes=800, frames=5)
    allowed = rows["state"][:, 0] < 0.3
    recorded = []

    def recording_margin(latent, constraint):
        recorded.append((latent, constraint))
        return (latent[:, :2] - constraint[:, :2]).norm(dim=-1, keepdim=True)

    near = {"similar": dubins_positions_within(0.2), "label_key": "state"}
    similar_pair_scores(
        rows, recording_margin, eps=0.2, num_pairs=150, constraint_mask=allowed, **near
    )
    [(states, constraints)] = recorded
    assert allowed[constraints[:, 2].long()].all()
    assert not allowed[states[:, 2].long()].all()  # states may be any row
    # No episode twice, constraints included.
    used = torch.cat((states[:, 2], constraints[:, 2])).long()
    assert rows["episode"][used].unique().numel() == 300
    with pytest.raises(ValueError, match="constraint_mask"):
        similar_pair_scores(
            rows, recording_margin, eps=0.2, num_pairs=5, constraint_mask=allowed[:10], **near
        )


def test_one_row_per_group_draws_every_row_of_a_group():
    from tensordict import TensorDict

    from anysafe_trl.calibration import one_row_per_group

    rows = TensorDict(episode=torch.tensor([3, 3, 3, 0, 7, 7]), batch_size=[6])
    seen = set()
    for seed in range(40):
        picked = one_row_per_group(rows, "episode", torch.Generator().manual_seed(seed))
        assert rows["episode"][picked].tolist() == [0, 3, 7]
        seen.update(picked.tolist())
    assert seen == set(range(6))
    preferred = torch.tensor([False, True, False, False, False, False])
    for seed in range(10):
        picked = one_row_per_group(
            rows, "episode", torch.Generator().manual_seed(seed), prefer=preferred
        )
        assert picked[1].item() == 1  # episode 3 always gives its preferred row
    with pytest.raises(ValueError, match="1-D"):
        one_row_per_group(TensorDict(episode=torch.zeros(4, 2), batch_size=[4]), "episode")


def test_calibration_result_round_trip_and_threshold_transform_on_env_and_buffer(tmp_path):
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from anysafe_trl.calibration import CalibrationResult, ThresholdTransform
    from anysafe_trl.checkpoints import CheckpointError
    from anysafe_trl.envs import LatentImaginationEnv
    from anysafe_trl.modules import CosineMargin
    from anysafe_trl.transforms import ConstraintRelabel
    from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

    result = CalibrationResult.fit(
        torch.linspace(-1, 0, 99), alpha=0.1, eps=0.5, split="calibration", projector="none"
    )
    result.save(tmp_path / "delta.pt")
    assert CalibrationResult.load(tmp_path / "delta.pt") == result
    with pytest.raises(CheckpointError):
        CalibrationResult.load(tmp_path / "absent.pt")

    model = RSSMWorldModel(
        RSSMConfig(image_size=32, stoch_dim=4, deter_dim=6, hidden_dim=8, channels=4)
    )
    starts = model.initial_state(torch.Size([10])).apply(torch.randn_like)
    bank = torch.randn(20, 10)
    env = TransformedEnv(LatentImaginationEnv(model, starts, num_envs=3, seed=0))
    env.append_transform(ConstraintRelabel(bank, CosineMargin(torch.nn.Identity()), seed=0))
    env.append_transform(ThresholdTransform(result))
    check_env_specs(env)
    rollout = env.rollout(4)
    assert torch.equal(rollout["next", "unsafe"], rollout["next", "margin"] <= result.delta)
    torch.testing.assert_close(
        rollout["next", "threshold_distance"], rollout["next", "margin"] - result.delta
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(12), batch_size=6, transform=ThresholdTransform(result)
    )
    buffer.extend(rollout.reshape(-1).select("margin").to_tensordict())
    sample = buffer.sample()
    assert torch.equal(sample["unsafe"], sample["margin"] <= result.delta)


def _failure_rows():
    xy = torch.rand(400, 2, generator=torch.Generator().manual_seed(0))
    # Every image twice (a posterior and a single-image latent), four frames per episode.
    rows = TensorDict(
        latent=torch.cat((xy, xy + 0.01)) + 1.0,
        xy=torch.cat((xy, xy)),
        episode=(torch.arange(400) // 4).repeat(2),
        batch_size=[800],
    )
    centres = torch.rand(60, 2, generator=torch.Generator().manual_seed(1))
    constraints = TensorDict(latent=centres + 1.0, xy=centres, batch_size=[60])
    return rows, constraints


def test_failure_pairs_take_one_failure_state_per_constraint_each_episode_once():
    rows, constraints = _failure_rows()
    pairs = []

    def near(candidates, constraint):
        return (candidates["xy"] - constraint["xy"]).norm(dim=-1) < 0.15

    class Recording(torch.nn.Module):
        def forward(self, latent, constraint):
            pairs.append((latent.clone(), constraint.clone()))
            return CosineMargin(torch.nn.Identity())(latent, constraint)

    scores = failure_pair_scores(
        rows, constraints, Recording(), in_failure=near, group_key="episode"
    )
    latents, constraint_latents = pairs[0]
    assert len(scores) == len(latents) == len(constraint_latents) <= 60
    assert len(scores) > 30  # few constraints lack a failure state at this radius
    # each pair is a failure of its constraint, and no episode is used twice
    assert ((latents - constraint_latents).norm(dim=-1) < 0.15 + 0.02).all()
    used = [int(((rows["latent"] == latent).all(-1)).nonzero()[0]) % 400 for latent in latents]
    episodes = [index // 4 for index in used]
    assert len(set(episodes)) == len(episodes)
    again = failure_pair_scores(
        rows, constraints, Recording(), in_failure=near, group_key="episode"
    )
    assert torch.equal(scores, again)


def test_failure_pairs_skip_constraints_without_failure_states_and_check_keys():
    rows, constraints = _failure_rows()
    margin = CosineMargin(torch.nn.Identity())

    def nowhere(candidates, constraint):
        return torch.zeros(candidates.shape[0], dtype=torch.bool)

    with pytest.raises(RuntimeError, match="no constraint"):
        failure_pair_scores(rows, constraints, margin, in_failure=nowhere)
    with pytest.raises(KeyError, match="'picture'"):
        failure_pair_scores(rows, constraints, margin, in_failure=nowhere, group_key="picture")
    with pytest.raises(KeyError, match="constraints have no 'latent'"):
        failure_pair_scores(rows, constraints.exclude("latent"), margin, in_failure=nowhere)
