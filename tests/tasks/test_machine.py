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
