import pytest
import torch

from anysafe_trl.tasks.dubins import (
    DubinsCarEnv,
    DubinsCarParams,
    EulerAvoidSet,
    GroundTruthFilter,
    PursuitPolicy,
    check_rollouts,
    sample_safe_starts,
)


def recorded(policy, switches):
    def act(td):
        out = policy(td)
        switches.append(out["filtered"])
        return out

    return act


def test_the_oracle_keeps_every_safe_start_safe_and_drives_close_to_the_disk():
    params, eps, count = DubinsCarParams(), 0.5, 64
    truth = EulerAvoidSet(eps, speed=params.speed, dt=params.dt, max_turn_rate=params.max_turn_rate)
    generator = torch.Generator().manual_seed(0)
    centres = torch.rand(count, 2, generator=generator) - 0.5
    starts = sample_safe_starts(truth, centres, facing=0.3, generator=generator)
    env = DubinsCarEnv(count, from_pixels=False)
    alone = check_rollouts(env, PursuitPolicy(centres), starts, centres, eps)
    assert alone["failed"].all()  # every start heads at its disk
    switches = []
    oracle = GroundTruthFilter(PursuitPolicy(centres), truth, centres, params)
    results = check_rollouts(env, recorded(oracle, switches), starts, centres, eps)
    assert not results["failed"].any()
    # least restrictive: it lets the pursuit drive to the edge of the disk
    overshoot = results["min_distance"] - eps
    assert overshoot.max() < 0.05
    filtered = torch.cat(switches, -1)
    assert filtered.any(-1).all() and filtered.float().mean() < 0.5


def test_the_oracle_refuses_bad_settings():
    truth = EulerAvoidSet(0.5, speed=1.0, dt=0.05, max_turn_rate=1.25)
    with pytest.raises(ValueError, match="centres"):
        GroundTruthFilter(
            PursuitPolicy(torch.zeros(2, 2)), truth, torch.zeros(2), DubinsCarParams()
        )
    with pytest.raises(ValueError, match="candidates"):
        GroundTruthFilter(
            PursuitPolicy(torch.zeros(2, 2)),
            truth,
            torch.zeros(2, 2),
            DubinsCarParams(),
            candidates=1,
        )
