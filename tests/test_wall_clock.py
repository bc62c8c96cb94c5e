"""The run's wall-clock limit ends a simulator step that takes too long: a plan inside one
step can take minutes (`dishwash wash`'s home run, given 60 s, took 248)."""

import signal
import time

import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import LeafSystem

from dishwash.manipulation.run import WallClockLimit, unfinished, wall_clock


class _Slow(LeafSystem):
    """A periodic event that takes `seconds` of wall-clock time, as a long plan does, and
    takes every Exception of its own as a failure, as the planners do."""

    def __init__(self, seconds: float):
        super().__init__()
        self.seconds, self.calls = seconds, 0
        self.DeclarePeriodicPublishEvent(0.1, 0.0, self._publish)

    def _publish(self, context):
        self.calls += 1
        try:
            end = time.perf_counter() + self.seconds
            while time.perf_counter() < end:  # busy, as a solver is
                pass
        except Exception:  # noqa: BLE001 - the planners' catch-all
            pass


def _timer():
    """SIGALRM's handler and the time left on the timer (pytest-timeout may have set one)."""
    return signal.getsignal(signal.SIGALRM), signal.getitimer(signal.ITIMER_REAL)[0]


def _put_back(before):
    handler, left = _timer()
    assert handler is before[0]
    assert (left == 0.0) if before[1] == 0.0 else (0.0 < left <= before[1])


def test_the_wall_clock_ends_a_step_that_takes_too_long():
    before = _timer()
    slow = _Slow(5.0)
    simulator = Simulator(slow)
    t0 = time.perf_counter()
    with pytest.raises(WallClockLimit), wall_clock(0.3):
        simulator.AdvanceTo(1.0)
    assert time.perf_counter() - t0 < 1.5
    assert slow.calls == 1  # inside the first event, through Drake's C++ and the catch-all
    _put_back(before)


def test_a_run_within_its_wall_clock_is_left_alone():
    before = _timer()
    quick = _Slow(0.01)
    with wall_clock(5.0):
        Simulator(quick).AdvanceTo(0.35)
    assert quick.calls == 4
    _put_back(before)
    with wall_clock(None):  # no limit
        Simulator(_Slow(0.01)).AdvanceTo(0.1)


def test_a_timer_set_before_is_put_back():
    signal.setitimer(signal.ITIMER_REAL, 0.0)  # none of pytest-timeout's, for this test
    rang = []
    handler = signal.signal(signal.SIGALRM, lambda *_: rang.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 30.0)
        with pytest.raises(WallClockLimit), wall_clock(0.2):
            Simulator(_Slow(5.0)).AdvanceTo(1.0)
        assert 29.0 < signal.getitimer(signal.ITIMER_REAL)[0] <= 30.0
        signal.setitimer(signal.ITIMER_REAL, 0.2)  # one that rings first rings
        with wall_clock(30.0):
            Simulator(_Slow(0.5)).AdvanceTo(0.1)
        assert rang == [1]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, handler)


def test_an_unfinished_run_names_its_step_or_the_first_perception():
    assert unfinished("follow bowl", True, 60.0, 400.0) == {
        "kind": "other", "step": "follow bowl",
        "message": "stopped after 60 s of wall-clock time"}
    # stopped before any step was requested (`wash`'s home run from an empty cache)
    assert unfinished("", True, 60.0, 400.0)["step"] == "the first perception"
    assert unfinished("reach lever", False, None, 400.0)["message"] == (
        "not done after 400 s of simulated time")
