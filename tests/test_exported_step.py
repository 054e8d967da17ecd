"""The exported control step: the tracker and the filter of a rollout, as one torch program."""

import subprocess
import sys

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from anysafe_trl.modules import (
    CriticRefinedActor,
    LeastRestrictiveFilter,
    SafetyFilterStep,
    export_safety_filter,
    load_exported_filter,
    make_constraint_actor,
    make_constraint_critic,
)
from anysafe_trl.tasks.dubins import DubinsCarEnv
from anysafe_trl.transforms import LatentTracker
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel

STEPS = 6
ENVS = 2


def make_parts(threshold=0.0, constraint=None):
    torch.manual_seed(0)
    model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4)).eval()
    sizes = dict(hidden=(16,), constraint_embed=8)
    actor = make_constraint_actor(12, 12, 1, **sizes)
    critic = make_constraint_critic(12, 12, 1, **sizes)
    turns = TensorDictModule(
        lambda z: torch.sin(3 * z[..., :1]).clamp(-1, 1), ["latent"], ["action"]
    )
    fallback = CriticRefinedActor(actor, critic, torch.linspace(-1, 1, 5)[:, None])
    shield = LeastRestrictiveFilter(
        turns, fallback, critic, threshold=threshold, constraint=constraint
    )
    return LatentTracker(model), shield


@pytest.fixture(scope="module")
def rollout_and_program(tmp_path_factory):
    tracker, _ = make_parts()
    env = DubinsCarEnv(num_envs=ENVS, seed=0)
    constraint_observation = env.reset()[0].select("pixels", "proprio")
    with torch.no_grad():
        constraint = tracker.world_model.encode_single(constraint_observation.unsqueeze(0))
    constraint = constraint["latent"][0]
    # A threshold at the median value of a first rollout, so that the filter both trusts the
    # task policy and takes over.
    tracker, pilot = make_parts(threshold=0.0, constraint=constraint)
    values = TransformedEnv(env, tracker).rollout(STEPS, pilot)["safety_value"]
    tracker, shield = make_parts(threshold=float(values.median()), constraint=constraint)
    rollout = TransformedEnv(DubinsCarEnv(num_envs=ENVS, seed=0), tracker).rollout(STEPS, shield)
    path = export_safety_filter(
        tracker, shield, tmp_path_factory.mktemp("export") / "filter.pt2", batch=ENVS
    )
    return rollout, constraint_observation, path


def replay(program, rollout, constraint_observation):
    """The program's outputs on the rollout's observations, step by step."""
    first = torch.ones(ENVS, 1, dtype=torch.bool)
    zeros = torch.zeros(ENVS, 4), torch.zeros(ENVS, 8)
    no_action = torch.zeros(ENVS, 1)
    image = constraint_observation["pixels"].expand(ENVS, -1, -1, -1)
    proprio = constraint_observation["proprio"].expand(ENVS, -1)
    constraint = program(
        image, proprio, no_action, *zeros, first, no_action, torch.zeros(ENVS, 12)
    )["latent"]
    outputs, state, previous = [], zeros, no_action
    for t in range(STEPS):
        row = rollout[:, t]  # the observation at t, and the latent the tracker wrote for it
        out = program(
            row["pixels"],
            row["proprio"],
            previous,
            *state,
            first if t == 0 else ~first,
            row["task_action"],
            constraint,
        )
        outputs.append(out)
        state, previous = (out["state"], out["belief"]), out["action"]
    return outputs


def test_the_exported_step_repeats_the_tracked_filtered_rollout(rollout_and_program):
    rollout, constraint_observation, path = rollout_and_program
    outputs = replay(load_exported_filter(path), rollout, constraint_observation)
    for t, out in enumerate(outputs):
        row = rollout[:, t]
        torch.testing.assert_close(out["latent"], row["latent"])
        torch.testing.assert_close(out["safety_value"], row["safety_value"])
        assert torch.equal(out["filtered"], row["filtered"]), t
        torch.testing.assert_close(out["action"], row["action"])
    filtered = torch.stack([out["filtered"] for out in outputs])
    assert filtered.any() and not filtered.all()  # both branches were exercised


def test_the_exported_step_runs_without_this_library(rollout_and_program, tmp_path):
    _, constraint_observation, path = rollout_and_program
    script = f"""
import sys, torch
step = torch.export.load({str(path)!r}).module()
pixels = torch.zeros({ENVS}, 3, 64, 64, dtype=torch.uint8)
out = step(pixels, torch.zeros({ENVS}, 2), torch.zeros({ENVS}, 1), torch.zeros({ENVS}, 4),
           torch.zeros({ENVS}, 8), torch.ones({ENVS}, 1, dtype=torch.bool),
           torch.zeros({ENVS}, 1), torch.zeros({ENVS}, 12))
loaded = sorted(name for name in sys.modules
                if name.split(".")[0] in ("anysafe_trl", "tensordict", "torchrl"))
print(sorted(out), tuple(out["action"].shape), loaded)
"""
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=tmp_path
    )
    assert result.stdout.split("\n")[0] == (
        "['action', 'belief', 'filtered', 'latent', 'safety_value', 'state'] (2, 1) []"
    )


def test_a_nan_observation_makes_the_exported_step_stop(rollout_and_program):
    _, _, path = rollout_and_program
    program = load_exported_filter(path)
    proprio = torch.tensor([[float("nan"), 0.0], [0.0, 0.0]])
    out = program(
        torch.zeros(ENVS, 3, 64, 64, dtype=torch.uint8),
        proprio,
        torch.zeros(ENVS, 1),
        torch.zeros(ENVS, 4),
        torch.zeros(ENVS, 8),
        torch.ones(ENVS, 1, dtype=torch.bool),
        torch.ones(ENVS, 1),
        torch.zeros(ENVS, 12),
    )
    assert out["filtered"][0].item() and out["action"][0].item() == 0.0
    assert torch.isfinite(out["action"]).all()


def test_a_missing_or_partial_file_is_refused_by_name(rollout_and_program, tmp_path):
    _, _, path = rollout_and_program
    with pytest.raises(FileNotFoundError, match="no exported filter at"):
        load_exported_filter(tmp_path / "missing.pt2")
    partial = tmp_path / "partial.pt2"
    partial.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="partial.pt2 is not a whole torch.export program"):
        load_exported_filter(partial)


def test_an_export_that_cannot_know_its_inputs_is_refused(tmp_path):
    tracker, shield = make_parts()
    with pytest.raises(ValueError, match="no constraint of its own; pass constraint_dim"):
        export_safety_filter(tracker, shield, tmp_path / "f.pt2")
    with pytest.raises(ValueError, match="batch must be an int >= 1"):
        export_safety_filter(tracker, shield, tmp_path / "f.pt2", batch=0, constraint_dim=12)
    reading = LeastRestrictiveFilter(
        shield.task_policy,
        TensorDictModule(lambda z, g: z[..., :1], ["latent", "goal"], ["action"]),
        shield.critic,
        threshold=0.0,
    )
    with pytest.raises(ValueError, match=r"reads \['goal'\]"):
        SafetyFilterStep(tracker, reading)
    assert not (tmp_path / "f.pt2").exists()
