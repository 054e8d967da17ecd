import warnings

import pytest
import torch

from anysafe_trl import threads
from anysafe_trl.threads import ThreadOversubscriptionWarning, busy_cores, choose_threads


@pytest.fixture
def machine(monkeypatch):
    """A machine of 4 usable cores whose busy cores the test sets."""
    state = {"busy": 0.0}
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    monkeypatch.setattr(threads, "busy_cores", lambda interval: state["busy"])
    return state


@pytest.mark.parametrize(("busy", "expected"), [(0.0, 4), (0.3, 4), (1.2, 3), (2.6, 1), (7.0, 1)])
def test_the_measured_count_is_the_cores_others_leave_free_and_at_least_one(
    machine, busy, expected
):
    machine["busy"] = busy
    assert choose_threads() == expected


def test_asking_for_more_threads_than_free_cores_warns_and_is_obeyed(machine):
    machine["busy"] = 1.0
    with pytest.warns(ThreadOversubscriptionWarning, match="4 torch threads on 4 usable cores"):
        assert choose_threads(4) == 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert choose_threads(3) == 3  # fits the free cores: no warning


def test_omp_num_threads_is_kept_as_the_request(machine, monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    try:
        torch.set_num_threads(2)
        machine["busy"] = 3.5  # one core free: the request is kept, with a warning
        with pytest.warns(ThreadOversubscriptionWarning):
            assert choose_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("requested", [0, -2, 1.5])
def test_a_thread_count_that_is_not_a_positive_integer_is_refused(requested):
    with pytest.raises(ValueError, match="requested must be a positive integer"):
        choose_threads(requested)


def test_busy_cores_reads_the_share_of_busy_time_over_the_interval(monkeypatch):
    # (busy, total) jiffies summed over 2 cores: 150 of 200 were busy during the interval
    readings = iter([(1000, 4000), (1150, 4200)])
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 2)
    assert busy_cores(0.01) == pytest.approx(1.5)


def test_busy_cores_refuses_a_non_positive_interval():
    with pytest.raises(ValueError, match="interval must be positive"):
        busy_cores(0.0)
