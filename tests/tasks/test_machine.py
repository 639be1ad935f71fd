"""The task state-machine pattern: work in on-enter callbacks, retries, timeouts, failed/aborted reasons."""

import threading
import time

import pytest

from cell.core.errors import DeviceError
from tasks.machine import StepTask, TaskFailedError


class _Task(StepTask):
    STATES = ("a", "b", "c")
    EXTRA_EDGES = (("b", "a"),)

    def __init__(self, behaviour=None, timeouts=None):
        super().__init__(timeouts or {"a": 5.0, "b": 5.0, "c": 5.0})
        self.behaviour = behaviour or {}
        self.order = []
        self.stops = []
        self.interrupt = threading.Event()

    def _do(self, name):
        self.order.append(name)
        act = self.behaviour.get(name)
        if callable(act):
            return act(self)
        return None

    def work_a(self):
        self.set_result("A")
        return self._do("a")

    def work_b(self):
        return self._do("b")

    def work_c(self):
        return self._do("c")

    def safe_stop(self, reason):
        self.stops.append(reason)

    def on_state_timeout(self, state):
        self.interrupt.set()


def test_runs_every_state_in_order_and_keeps_results():
    """With no errors the task visits every state once, in order, ends in done and keeps each result."""
    t = _Task()
    assert t.run() is None
    assert t.state == "done" and t.order == ["a", "b", "c"]
    assert t.result_of("a") == "A" and [r.state for r in t.records] == ["a", "b", "c"]
    assert [(x.source, x.dest) for x in t.transitions][-1] == ("c", "done")
    assert not t.stops


def test_retry_edge_revisits_a_state():
    """A state may send the task back along a declared edge; the revisit is recorded."""
    t = _Task({"b": lambda task: "a" if task.visits("b") == 1 else None})
    t.run()
    assert t.order == ["a", "b", "a", "b", "c"] and t.state == "done"
    assert [r.visit for r in t.records if r.state == "a"] == [1, 2]


@pytest.mark.parametrize("state", ["a", "b", "c"])
def test_every_state_reaches_failed_and_aborted(state):
    """A TaskFailedError in any state ends in failed (or aborted) with that code and state, and safe-stops once."""
    def fail(task):
        raise TaskFailedError("target_not_found", "nothing there")

    def abort(task):
        raise TaskFailedError("operator_abort", "stop", abort=True)

    for how, final in ((fail, "failed"), (abort, "aborted")):
        t = _Task({state: how})
        reason = t.run()
        assert t.state == final and reason.state == state
        assert len(t.stops) == 1 and t.stops[0] is reason


def test_device_error_becomes_device_fault():
    """An unexpected DeviceError is recorded as device_fault with its message."""
    def boom(task):
        raise DeviceError("camera: no frames within 0.5 s")

    reason = _Task({"b": boom}).run()
    assert reason.code == "device_fault" and "no frames" in reason.detail


def test_overrunning_state_times_out_and_watchdog_interrupts():
    """A state that blocks past its timeout is interrupted by the watchdog and fails with timeout."""
    def block(task):
        task.interrupt.wait(5.0)
        return None

    t = _Task({"b": block}, timeouts={"a": 5.0, "b": 0.05, "c": 5.0})
    t0 = time.monotonic()
    reason = t.run()
    assert time.monotonic() - t0 < 2.0
    assert reason.code == "timeout" and reason.state == "b" and t.state == "failed"
    assert "0.05 s" in reason.detail


def test_ctrl_c_is_recorded_as_aborted_then_reraised():
    """KeyboardInterrupt in a state ends in aborted/operator_abort, safe-stops, then propagates."""
    def ctrl_c(task):
        raise KeyboardInterrupt

    t = _Task({"c": ctrl_c})
    with pytest.raises(KeyboardInterrupt):
        t.run()
    assert t.state == "aborted" and t.reason.code == "operator_abort" and len(t.stops) == 1


def test_missing_timeout_is_refused():
    """Every work state needs a timeout."""
    with pytest.raises(ValueError, match="no timeout"):
        _Task(timeouts={"a": 1.0})


class _Clock:
    """A clock that moves only when a state's work (or the safe stop) says so."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


class _TimedTask(_Task):
    """Each state's work takes `work_s[state]` seconds of the fake clock; the safe stop takes 5 s."""

    def __init__(self, work_s, behaviour=None, timeouts=None):
        self.clock_ = _Clock()
        super().__init__(behaviour, timeouts)
        self.clock = self.clock_
        self.work_s = work_s

    def _do(self, name):
        self.clock_.now += self.work_s[name]
        return super()._do(name)

    def safe_stop(self, reason):
        self.clock_.now += 5.0
        super().safe_stop(reason)


def test_each_transition_is_stamped_when_it_happens():
    """"A -> B" carries the time A's work ended (the sum of the earlier states' durations), before B's work."""
    t = _TimedTask({"a": 1.0, "b": 2.0, "c": 4.0})
    t.run()
    assert [(x.source, x.dest, x.t_s) for x in t.transitions] == [
        ("idle", "a", 0.0), ("a", "b", 1.0), ("b", "c", 3.0), ("c", "done", 7.0)]
    # each record starts at the transition into it and lasts its work
    assert [(r.state, r.start_s, r.duration_s) for r in t.records] == [("a", 0.0, 1.0), ("b", 1.0, 2.0),
                                                                        ("c", 3.0, 4.0)]


def test_failure_and_retry_transitions_are_stamped_before_the_safe_stop():
    """A retry edge is stamped when it is taken; "b -> failed" before the 5 s safe stop, not after it."""
    def fail_second(task):
        if task.visits("b") == 2:
            raise TaskFailedError("target_not_found", "nothing there")
        return "a"

    t = _TimedTask({"a": 1.0, "b": 2.0, "c": 4.0}, {"b": fail_second})
    t.run()
    assert [(x.source, x.dest, x.t_s) for x in t.transitions] == [
        ("idle", "a", 0.0), ("a", "b", 1.0), ("b", "a", 3.0), ("a", "b", 4.0), ("b", "failed", 6.0)]
    assert t.elapsed_s() == 11.0 and len(t.stops) == 1


def test_timeout_transition_is_stamped_when_the_state_gives_up():
    """A state that overruns its timeout goes to failed at the time its work gave up, before the safe stop."""
    def block(task):
        task.interrupt.wait(5.0)
        task.clock_.now += 0.5  # the fake clock: the half second the overrun took
        return None

    t = _TimedTask({"a": 1.0, "b": 0.0, "c": 4.0}, {"b": block}, timeouts={"a": 5.0, "b": 0.05, "c": 5.0})
    reason = t.run()
    assert reason.code == "timeout"
    assert [(x.source, x.dest, x.t_s) for x in t.transitions][-1] == ("b", "failed", 1.5)
    assert t.elapsed_s() == 6.5
