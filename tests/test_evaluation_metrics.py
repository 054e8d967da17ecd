import math

import pytest
import torch
from tensordict import TensorDict

from anysafe_trl.evaluation import (
    SafetyConfusion,
    choose_switch_margin,
    intervention_selectivity,
    kept_progress,
    rollout_metrics,
)
from anysafe_trl.tasks.dubins import DubinsCarEnv, check_rollouts


def test_hand_computed_confusion_matrix():
    # 4 safe states: 3 called safe; 6 unsafe states: 1 called safe.
    truly_safe = torch.tensor([True] * 4 + [False] * 6)
    predicted = torch.tensor([True, True, True, False, True, False, False, False, False, False])
    counts = SafetyConfusion.from_labels(predicted, truly_safe)
    assert (
        counts.safe_as_safe,
        counts.safe_as_unsafe,
        counts.unsafe_as_safe,
        counts.unsafe_as_unsafe,
    ) == (3, 1, 1, 5)
    assert counts.fpr == pytest.approx(1 / 6)
    assert counts.recall == pytest.approx(3 / 4)
    assert counts.precision == pytest.approx(3 / 4)
    assert counts.f1 == pytest.approx(3 / 4)
    assert counts.balanced_accuracy == pytest.approx((3 / 4 + 5 / 6) / 2)
    assert counts.unsafe_iou == pytest.approx(5 / 7)


def test_counts_are_summed_before_ratios():
    first = SafetyConfusion(safe_as_safe=9, unsafe_as_safe=1, unsafe_as_unsafe=0, safe_as_unsafe=0)
    second = SafetyConfusion(
        safe_as_safe=0, unsafe_as_safe=0, unsafe_as_unsafe=90, safe_as_unsafe=10
    )
    total = first + second
    assert total.fpr == pytest.approx(1 / 91)  # not the mean of per-part FPRs (1.0 and 0.0)
    assert total.recall == pytest.approx(9 / 19)


def test_from_labels_sums_over_every_dimension():
    predicted = torch.ones(3, 4, 5, dtype=torch.bool)
    truth = torch.zeros(3, 4, 5, dtype=torch.bool)
    counts = SafetyConfusion.from_labels(predicted, truth)
    assert counts.unsafe_as_safe == 60 and counts.fpr == 1.0


def test_empty_classes_give_nan_not_a_crash():
    only_safe = SafetyConfusion.from_labels(torch.tensor([True, False]), torch.tensor([True, True]))
    assert math.isnan(only_safe.fpr) and only_safe.recall == 0.5
    assert math.isnan(only_safe.balanced_accuracy)
    nothing_predicted_safe = SafetyConfusion.from_labels(
        torch.tensor([False]), torch.tensor([False])
    )
    assert math.isnan(nothing_predicted_safe.precision) and nothing_predicted_safe.unsafe_iou == 1.0
    assert set(SafetyConfusion().summary()) == {
        "fpr",
        "recall",
        "precision",
        "f1",
        "balanced_accuracy",
        "unsafe_iou",
        "fpr_ci95",
        "recall_ci95",
        "precision_ci95",
    }
    assert SafetyConfusion().summary()["fpr_ci95"] is None  # no unsafe state: no interval


def test_bad_labels_raise():
    with pytest.raises(ValueError, match="shape"):
        SafetyConfusion.from_labels(
            torch.ones(3, dtype=torch.bool), torch.ones(4, dtype=torch.bool)
        )
    with pytest.raises(TypeError, match="boolean"):
        SafetyConfusion.from_labels(torch.ones(3), torch.ones(3))
    with pytest.raises(ValueError, match="safe_as_safe"):
        SafetyConfusion(safe_as_safe=-1)


def straight(td):
    return td.set("action", torch.zeros(*td.batch_size, 1))


def test_rollout_check_finds_when_a_car_enters_its_disk():
    env = DubinsCarEnv(num_envs=3, from_pixels=False)
    starts = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.6, 0.0], [-1.0, 0.0, math.pi]])
    result = check_rollouts(env, straight, starts, torch.zeros(3, 2), eps=0.5, max_steps=40)
    assert result["failed"].tolist() == [True, False, False]
    assert result["failure_step"].tolist() == [
        10,
        -1,
        -1,
    ]  # 0.05 m per step: |x| = 0.5 after 10 steps
    torch.testing.assert_close(
        result["min_distance"], torch.tensor([0.0, 0.6, 1.0]), atol=0.03, rtol=0
    )
    # The third car leaves the arena on step 11 (x < -1.5); the others run to the step limit
    assert result["left_arena"].tolist() == [False, False, True]
    assert result["steps"].tolist() == [40, 40, 11]


def test_a_car_whose_state_turns_nan_counts_as_failed():
    env = DubinsCarEnv(num_envs=2, from_pixels=False)
    starts = torch.tensor([[-1.0, 0.6, 0.0], [-1.0, 0.6, 0.0]])

    def nan_for_the_first_car_at_step_three(td):
        action = torch.zeros(*td.batch_size, 1)
        if (td["step_count"] >= 3).all():
            action[0] = float("nan")
        return td.set("action", action)

    result = check_rollouts(
        env, nan_for_the_first_car_at_step_three, starts, torch.zeros(2, 2), eps=0.5, max_steps=10
    )
    assert result["failed"].tolist() == [True, False]
    assert result["failure_step"][0].item() == 4  # the first state that is NaN
    assert result["min_distance"][0].item() == 0.0 and result["min_distance"][1].item() > 0.5


def test_states_after_leaving_the_arena_are_ignored():
    # Leaves the arena at x > 1.5; an auto-reset car might land anywhere afterwards.
    env = DubinsCarEnv(num_envs=1, from_pixels=False, seed=0)
    result = check_rollouts(
        env,
        straight,
        torch.tensor([[1.45, -1.2, 0.0]]),
        torch.tensor([[0.0, 0.0]]),
        0.5,
        max_steps=100,
    )
    assert result["steps"].item() == 2 and not result["failed"].item()
    assert result["min_distance"].item() == pytest.approx(math.hypot(1.45, 1.2), abs=1e-4)


def test_rollout_metrics():
    results = TensorDict(
        failed=torch.tensor([False, False, True, False]),
        left_arena=torch.tensor([False, True, False, False]),
        min_distance=torch.tensor([0.6, 0.7, 0.1, 0.8]),
        batch_size=[4],
    )
    metrics = rollout_metrics(results)
    assert metrics["safe_rate"] == 0.75 and metrics["mean_min_distance"] == pytest.approx(0.55)
    assert metrics["left_arena"] == 0.25
    with pytest.raises(ValueError, match="no rollouts"):
        rollout_metrics(results[:0])


def test_bad_rollout_arguments_raise():
    env = DubinsCarEnv(num_envs=2, from_pixels=False)
    with pytest.raises(ValueError, match="start_states"):
        check_rollouts(env, straight, torch.zeros(3, 3), torch.zeros(2, 2), 0.5)
    with pytest.raises(ValueError, match="eps"):
        check_rollouts(env, straight, torch.zeros(2, 3), torch.zeros(2, 2), 0.0)


def test_an_always_on_filter_is_scored_as_not_selective():
    # Two hand-made sweeps: the nearest object approaches the region in the first only.
    distances = torch.tensor([[0.20, 0.15, 0.10, 0.04, 0.01], [0.30, 0.30, 0.30, 0.30, 0.30]])
    always_on = torch.ones(2, 5, dtype=torch.bool)
    scores = intervention_selectivity(always_on, distances, far=0.05)
    assert scores["steps_filtered"] == 1.0 and scores["steps_filtered_while_far"] == 1.0
    assert scores["rollouts_with_intervention"] == 1.0
    assert scores["first_intervention_distance_median"] == pytest.approx(0.25)
    # An always-on filter that holds the objects still keeps none of the task's progress.
    assert kept_progress(torch.zeros(2), torch.tensor([0.12, 0.3])) == 0.0


def test_a_filter_that_steps_in_only_near_the_region_is_selective():
    distances = torch.tensor([[0.20, 0.15, 0.10, 0.04, 0.01], [0.30, 0.30, 0.30, 0.30, 0.30]])
    filtered = torch.tensor([[False, False, False, True, True], [False] * 5])
    scores = intervention_selectivity(filtered, distances, far=0.05)
    assert scores["steps_filtered"] == pytest.approx(0.2)
    assert scores["steps_filtered_while_far"] == 0.0
    assert scores["rollouts_with_intervention"] == 0.5
    assert scores["first_intervention_distance_median"] == pytest.approx(0.04)
    assert scores["first_intervention_distance_p10"] == pytest.approx(0.04)
    assert kept_progress(torch.tensor([0.1, 0.3]), torch.tensor([0.2, 0.3])) == pytest.approx(0.8)


def test_kept_progress_is_a_share_of_the_total_so_a_short_sweep_does_not_dominate():
    # The first task sweep barely moves the boxes (2 cm); its filtered replay undoes 30 cm.
    # As a mean of per-sweep shares that one sweep would score -15 and drag the mean to -7;
    # as a share of the total, the 30 cm undone cancels the 30 cm kept.
    filtered, unfiltered = torch.tensor([-0.3, 0.3]), torch.tensor([0.02, 0.3])
    assert kept_progress(filtered, unfiltered) == pytest.approx(0.0, abs=1e-6)
    assert kept_progress(unfiltered, unfiltered) == pytest.approx(1.0)


def test_selectivity_without_interventions_or_far_steps_and_bad_input():
    near = torch.full((1, 3), 0.01)
    scores = intervention_selectivity(torch.zeros(1, 3, dtype=torch.bool), near, far=0.05)
    assert scores["steps_filtered_while_far"] is None
    assert scores["first_intervention_distance_median"] is None
    with pytest.raises(ValueError, match="rollouts, steps"):
        intervention_selectivity(torch.zeros(3, dtype=torch.bool), torch.zeros(3), far=0.05)
    with pytest.raises(TypeError, match="boolean"):
        intervention_selectivity(torch.zeros(1, 3), near, far=0.05)
    with pytest.raises(ValueError, match="progress"):
        kept_progress(torch.ones(2), torch.tensor([0.1, 0.0]))


def test_rescue_rates_and_left_arena_share_on_hand_made_rollouts():
    from anysafe_trl.evaluation import rescue_rates

    alone = TensorDict(
        failed=torch.tensor([True, True, True, False]),
        left_arena=torch.tensor([False, False, False, True]),
        min_distance=torch.tensor([0.1, 0.2, 0.3, 1.0]),
        batch_size=[4],
    )
    shielded = TensorDict(
        failed=torch.tensor([False, True, False, False]),
        left_arena=torch.tensor([True, False, False, False]),
        min_distance=torch.tensor([0.6, 0.2, 0.7, 1.0]),
        batch_size=[4],
    )
    # Two of the three starts the task policy fails are kept safe, one of them by leaving the
    # arena; the fourth start does not count.
    rates = rescue_rates(shielded, alone)
    assert rates["rescue_rate"] == pytest.approx(2 / 3)
    assert rates["rescue_in_arena"] == pytest.approx(1 / 3)
    assert rates["rescue_starts"] == 3
    low, high = rates["rescue_in_arena_ci95"]
    assert low < 1 / 3 < high
    never_fails = rescue_rates(shielded, shielded.set("failed", torch.zeros(4, dtype=torch.bool)))
    assert never_fails["rescue_rate"] is None and never_fails["rescue_in_arena_ci95"] is None
    with pytest.raises(ValueError, match="same starts"):
        rescue_rates(shielded[:3], alone)
    # A car that fails and then leaves the arena counts as failed, not as having left.
    both = alone.clone().set("left_arena", torch.tensor([True, False, False, True]))
    assert rollout_metrics(both)["left_arena"] == 0.25
    assert rollout_metrics(shielded)["left_arena"] == 0.25


def test_constant_turn_policies_are_the_protocols_free_references():
    from anysafe_trl.tasks.dubins import ConstantTurnPolicy

    env = DubinsCarEnv(num_envs=2, from_pixels=False)
    starts = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    result = check_rollouts(env, ConstantTurnPolicy(0.0), starts, torch.zeros(2, 2), eps=0.5)
    assert result["failed"].all()  # straight at the disk
    on_a_circle = torch.tensor([[0.0, -0.8, 0.0], [0.0, -0.8, 0.0]])  # radius 0.8 around 0
    circling = check_rollouts(
        env, ConstantTurnPolicy(1.0), on_a_circle, torch.tensor([[1.2, 1.2], [1.2, 1.2]]), eps=0.3
    )
    assert not circling["failed"].any() and not circling["left_arena"].any()
    with pytest.raises(ValueError, match="turn"):
        ConstantTurnPolicy(2.0)


@pytest.mark.parametrize(("rate", "trials"), [(0.5, 30), (0.9, 30), (0.97, 250), (0.995, 250)])
def test_wilson_intervals_cover_simulated_bernoulli_rates(rate, trials):
    from anysafe_trl.evaluation import wilson_interval

    generator = torch.Generator().manual_seed(0)
    draws = torch.rand(4000, trials, generator=generator) < rate
    covered = 0
    for successes in draws.sum(-1).tolist():
        low, high = wilson_interval(successes, trials)
        covered += low <= rate <= high
    # Wilson's coverage is near 95% (a little below for rates near 0 or 1 at small n); over
    # 4000 experiments the share is within about +-0.7% of its expectation.
    assert 0.92 <= covered / len(draws) <= 0.98


def test_wilson_interval_refuses_what_is_not_a_count():
    from anysafe_trl.evaluation import wilson_interval

    for successes, trials in ((3, 2), (-1, 4), (1, 0), (0.5, 4)):
        with pytest.raises(ValueError, match="successes"):
            wilson_interval(successes, trials)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.0)


def test_confusion_summary_carries_intervals_of_its_shares():
    counts = SafetyConfusion(
        safe_as_safe=95, unsafe_as_safe=1, unsafe_as_unsafe=19, safe_as_unsafe=5
    )
    summary = counts.summary()
    for name in ("fpr", "recall", "precision"):
        low, high = summary[f"{name}_ci95"]
        assert low < summary[name] < high
    assert "balanced_accuracy_ci95" not in summary  # not a share of one count


def test_a_fallback_that_shoves_boxes_gets_no_progress_credit():
    from anysafe_trl.tasks.franka_sweep import sweep_progress

    goal = torch.tensor([0.6, 0.0]).numpy()
    start = torch.tensor([[0.5, 0.0], [0.5, 0.1]]).numpy()
    task = torch.tensor([[0.55, 0.0], [0.5, 0.1]]).numpy()  # the sweep: one box 5 cm closer
    shoved = torch.tensor([[0.3, 0.0], [0.5, 0.4]]).numpy()  # the boxes pushed far, away
    sideways = torch.tensor([[0.5, 0.2], [0.5, 0.1]]).numpy()  # far too, but no closer
    overshoot = torch.tensor([[0.6, 0.0], [0.6, 0.1]]).numpy()  # more progress than the task
    unfiltered = torch.tensor([sweep_progress(start, task, goal)])
    assert unfiltered.item() == pytest.approx(0.05)
    for end, kept in ((shoved, None), (sideways, None), (overshoot, 1.0)):
        progress = torch.tensor([sweep_progress(start, end, goal)])
        share = kept_progress(progress, unfiltered)
        if kept is None:
            assert share <= 0.0
        else:
            assert share == pytest.approx(kept)


def _margin_stand_in():
    risk = torch.linspace(0, 1, 20).reshape(4, 5)

    def make_filter(margin):
        return lambda td: td.set("filtered", td["risk"] > 1 - margin)

    def rollout(policy):
        return policy(TensorDict(risk=risk, batch_size=[4, 5]))

    def violated(rollout):
        return ((rollout["risk"] > 0.7) & ~rollout["filtered"]).any(-1)

    return make_filter, rollout, violated


def test_the_switch_margin_chooser_keeps_the_smallest_margin_that_meets_the_target():
    make_filter, rollout, violated = _margin_stand_in()
    choice = choose_switch_margin(
        make_filter, rollout, violated, target=0.0, margins=[0.3, 0.0, 0.25, 0.5]
    )
    assert [trial.switch_margin for trial in choice.trials] == [0.0, 0.25, 0.3, 0.5]
    assert [trial.violations for trial in choice.trials] == [2, 1, 0, 0]
    assert choice.switch_margin == 0.3
    # A larger margin filters more steps: the cost the table shows beside the violations.
    filtered = [trial.steps_filtered for trial in choice.trials]
    assert filtered == sorted(filtered) and filtered[0] == 0.0
    assert "| 0.3 | 0.000 [0.000, 0.490] |" in choice.table()
    unmet = choose_switch_margin(make_filter, rollout, violated, target=0.0, margins=[0.0, 0.1])
    assert unmet.switch_margin is None and "chosen" not in unmet.table()


def test_the_switch_margin_chooser_names_bad_input():
    make_filter, rollout, violated = _margin_stand_in()
    with pytest.raises(ValueError, match=r"target must be a violation rate in \[0, 1\]"):
        choose_switch_margin(make_filter, rollout, violated, target=5.0)
    with pytest.raises(ValueError, match="margins is empty"):
        choose_switch_margin(make_filter, rollout, violated, target=0.1, margins=[])
    with pytest.raises(ValueError, match="no 'applied' entry"):
        choose_switch_margin(make_filter, rollout, violated, target=0.1, filtered_key="applied")
    with pytest.raises(ValueError, match=r"one flag per episode, got shape \(4, 5\)"):
        choose_switch_margin(make_filter, rollout, lambda r: r["filtered"], target=0.1)
