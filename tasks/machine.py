"""The state-machine pattern every task follows (the grasp trial, the calibration procedure).

A task is a sequence of work states on a `transitions` machine. Each state's work runs in its on-enter
callback and returns the next state (by default the next one in the sequence); its result is kept on
the task's record. `failed` and `aborted` are reachable from every state and carry a typed `Reason`.

- **Timeouts**: every state has a deadline from config. A watchdog calls `on_state_timeout(state)` from
  its timer thread when the deadline passes (a task aborts a running motion there); the work itself
  can ask `self.remaining_s()` to bound its device calls. A state that overran ends in `failed` with
  reason `timeout` naming the state.
- **Errors**: a `TaskFailedError` raised by the work goes to `failed` with its reason; any other `CellError`
  to `failed` with reason `device_fault` (naming the device when it is a `DeviceError`) or the task's
  own mapping (`reason_for`); Ctrl-C (`KeyboardInterrupt`) to `aborted` with `operator_abort`, after
  which `run()` re-raises it so that the caller can close its recordings and exit 130.
- **Safe stop**: entering `failed` or `aborted` calls `safe_stop(reason)` once.
- **Transitions** are stamped and logged when they happen: after the source state's work has ended and
  before the entered state's work (or the safe stop) begins; the entered state's record starts at that
  same time. (`after_state_change` would run only once the entered state's work had finished, since
  its on-enter callback is that work.)

Triggers queue (`queued=True`), so a chain of states runs as a loop, not as nested callbacks.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from transitions import Machine

from cell.core.errors import CellError, DeviceError

__all__ = ["Reason", "StateRecord", "StepTask", "TaskFailedError", "Transition"]

log = logging.getLogger(__name__)

FINAL_STATES = ("done", "failed", "aborted")


@dataclass(frozen=True)
class Reason:
    """Why a task ended in `failed` or `aborted`: a code from the task's list, the state it happened in,
    a human-readable detail and, for device faults, the device."""

    code: str
    state: str
    detail: str = ""
    device: str = ""

    def __str__(self) -> str:
        dev = f" ({self.device})" if self.device else ""
        return f"{self.code} in {self.state}{dev}: {self.detail}" if self.detail else f"{self.code} in {self.state}"


class TaskFailedError(CellError):
    """Raised by a state's work: the task goes to `failed` (or `aborted` with `abort=True`) with this code."""

    def __init__(self, code: str, detail: str = "", device: str = "", abort: bool = False) -> None:
        super().__init__(detail or code)
        self.code = code
        self.detail = detail
        self.device = device
        self.abort = abort


@dataclass
class StateRecord:
    """One visit of a state: when it started (seconds since the task started), how long it took, and
    what its work returned."""

    state: str
    start_s: float
    duration_s: float = 0.0
    result: Any = None
    visit: int = 1


@dataclass(frozen=True)
class Transition:
    """One state change, for the task's log: time since the task started, from, to."""

    t_s: float
    source: str
    dest: str


class StepTask:
    """Base of a task: subclasses set `STATES` (work states in order) and `EXTRA_EDGES` (retries, e.g.
    ("select_target", "capture")), and define `work_<state>()` methods returning the next state's name
    or None for the next one in order."""

    STATES: Sequence[str] = ()
    EXTRA_EDGES: Sequence[tuple[str, str]] = ()

    def __init__(self, timeouts_s: Mapping[str, float], clock: Callable[[], float] = time.monotonic) -> None:
        missing = [s for s in self.STATES if s not in timeouts_s]
        if missing:
            raise ValueError(f"no timeout for states {missing}")
        self.timeouts_s = dict(timeouts_s)
        self.clock = clock
        self.records: list[StateRecord] = []
        self.transitions: list[Transition] = []
        self.reason: Reason | None = None
        self.interrupted = False
        self._t0 = 0.0
        self._deadline = float("inf")
        self._timed_out = threading.Event()
        self._stopped = False
        states = [{"name": "idle"}]
        states += [{"name": s, "on_enter": "_enter_work"} for s in self.STATES]
        states += [{"name": "done"}, {"name": "failed", "on_enter": "_enter_end"},
                   {"name": "aborted", "on_enter": "_enter_end"}]
        self.machine = Machine(
            model=self, states=states, initial="idle", auto_transitions=False, queued=True, send_event=True,
            before_state_change="_log_transition",
        )
        order = list(self.STATES)
        edges = {("idle", order[0])}
        edges |= {(a, b) for a, b in zip(order, [*order[1:], "done"], strict=True)}
        edges |= set(self.EXTRA_EDGES)
        for src, dst in sorted(edges):
            self.machine.add_transition(f"go_{dst}", src, dst)
        work = [*self.STATES]
        self.machine.add_transition("fail", work, "failed")
        self.machine.add_transition("abort", work, "aborted")

    # ------------------------------------------------------------------------------------- running

    def run(self) -> Reason | None:
        """Run from the first state to `done`, `failed` or `aborted`; the `Reason`, or None when done.
        Re-raises `KeyboardInterrupt` after recording the abort."""
        self._t0 = self.clock()
        self.trigger(f"go_{self.STATES[0]}")
        if self.interrupted:
            raise KeyboardInterrupt
        return self.reason

    def elapsed_s(self) -> float:
        return self.clock() - self._t0

    def remaining_s(self) -> float:
        """Seconds left before the current state's deadline (never negative)."""
        return max(0.0, self._deadline - self.clock())

    @property
    def timed_out(self) -> bool:
        return self._timed_out.is_set()

    def visits(self, state: str) -> int:
        return sum(1 for r in self.records if r.state == state)

    def result_of(self, state: str) -> Any:
        """The result of the latest visit of `state` (None when it never ran)."""
        for r in reversed(self.records):
            if r.state == state:
                return r.result
        return None

    # ------------------------------------------------------------------------------- for subclasses

    def on_state_timeout(self, state: str) -> None:
        """Called from the watchdog thread when `state` overruns: interrupt what blocks (e.g. a motion)."""

    def safe_stop(self, reason: Reason) -> None:
        """Called once on entering `failed` or `aborted`: bring the devices to a safe state."""

    def reason_for(self, state: str, error: CellError) -> tuple[str, str]:
        """(code, device) for an unexpected `CellError` raised by `state`'s work."""
        if isinstance(error, DeviceError):
            return "device_fault", getattr(error, "device", "") or ""
        return "device_fault", ""

    # ---------------------------------------------------------------------------------- internals

    def _log_transition(self, event) -> None:
        """Runs before the state changes (before the entered state's on-enter work): the transition's time
        is the moment the source state's work ended."""
        self.transitions.append(Transition(self.elapsed_s(), event.transition.source, event.transition.dest))
        log.debug("%s -> %s", event.transition.source, event.transition.dest)

    def _enter_work(self, event) -> None:
        state = event.transition.dest
        rec = StateRecord(state, self.transitions[-1].t_s, visit=self.visits(state) + 1)  # entered then
        self.records.append(rec)
        timeout_s = self.timeouts_s[state]
        self._deadline = self.clock() + timeout_s
        self._timed_out.clear()
        watchdog = threading.Timer(timeout_s, self._watchdog_fired, args=(state,))
        watchdog.daemon = True
        watchdog.start()
        nxt: str | None = None
        failure: tuple[str, str, str, bool] | None = None  # code, detail, device, abort
        try:
            nxt = getattr(self, f"work_{state}")()
        except TaskFailedError as e:
            failure = (e.code, e.detail, e.device, e.abort)
        except KeyboardInterrupt:
            self.interrupted = True
            failure = ("operator_abort", "interrupted by the operator (Ctrl-C)", "", True)
        except CellError as e:
            code, device = self.reason_for(state, e)
            failure = (code, str(e), device, False)
        finally:
            watchdog.cancel()
            rec.duration_s = self.elapsed_s() - rec.start_s
        if self._timed_out.is_set() and not self.interrupted:
            detail = f"{state} took longer than its {timeout_s:g} s timeout"
            if failure:
                detail += f" ({failure[1]})"
            failure = ("timeout", detail, "", False)
        if failure:
            code, detail, device, abort = failure
            self.reason = Reason(code, state, detail, device)
            self.trigger("abort" if abort else "fail")
            return
        if nxt is not None and not isinstance(nxt, str):
            raise TypeError(f"work_{state} must return a state name or None, not {nxt!r}")
        order = list(self.STATES)
        dest = nxt or (order[order.index(state) + 1] if state != order[-1] else "done")
        self.trigger(f"go_{dest}")

    def _watchdog_fired(self, state: str) -> None:
        self._timed_out.set()
        try:
            self.on_state_timeout(state)
        except Exception:  # a timer thread has nobody to raise to; the main thread sees timed_out
            log.exception("interrupting %s after its timeout failed", state)

    def _enter_end(self, event) -> None:
        if self._stopped:
            return
        self._stopped = True
        assert self.reason is not None
        log.info("%s: %s", event.transition.dest, self.reason)
        try:
            self.safe_stop(self.reason)
        except KeyboardInterrupt:
            self.interrupted = True
        except CellError as e:
            log.error("safe stop after %s did not complete: %s", self.reason.code, e)

    def set_result(self, value: Any) -> None:
        """Keep `value` as the current state's result on its record."""
        self.records[-1].result = value

