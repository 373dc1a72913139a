"""The cell state machine, declared in one place (TRANSITIONS below).

Unknown events raise; every working state has a timeout (firing ``timeout`` -> FAULT); an error in
any listener becomes a FAULT; FAULT and ESTOP latch and are left only by ``reset``, which goes
through CONNECTING (ESTOP additionally needs the robot to report the e-stop clear).
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger(__name__)


class State(str, enum.Enum):
    BOOT = "BOOT"
    CONNECTING = "CONNECTING"
    IDLE = "IDLE"
    ACQUIRING = "ACQUIRING"      # RUNNING.ACQUIRING
    PERCEIVING = "PERCEIVING"    # RUNNING.PERCEIVING
    EXECUTING = "EXECUTING"      # RUNNING.EXECUTING
    PAUSED = "PAUSED"
    FAULT = "FAULT"
    ESTOP = "ESTOP"
    CALIBRATING = "CALIBRATING"
    SHUTDOWN = "SHUTDOWN"


RUNNING = frozenset({State.ACQUIRING, State.PERCEIVING, State.EXECUTING})
LATCHED = frozenset({State.FAULT, State.ESTOP})
# states that must not last forever; value = key of TimeoutsConfig
WORKING_TIMEOUTS = {
    State.CONNECTING: "connecting",
    State.ACQUIRING: "acquiring",
    State.PERCEIVING: "perceiving",
    State.EXECUTING: "executing",
    State.CALIBRATING: "calibrating",
    State.PAUSED: "paused",
}

S = State
_ANY_LIVE = [s for s in State if s not in (S.SHUTDOWN,)]
_ANY_OPERATING = [S.CONNECTING, S.IDLE, *RUNNING, S.PAUSED, S.CALIBRATING]

# (source states, event) -> target, optional guard name
TRANSITIONS: list[tuple[list[State], str, State, str | None]] = [
    ([S.BOOT], "configured", S.CONNECTING, None),
    ([S.CONNECTING], "connected", S.IDLE, None),
    ([S.IDLE], "start_task", S.ACQUIRING, None),
    ([S.ACQUIRING], "acquired", S.PERCEIVING, None),
    ([S.PERCEIVING], "perceived", S.EXECUTING, None),
    ([S.EXECUTING], "step_done", S.ACQUIRING, None),       # loops (depalletizing) re-perceive
    ([*RUNNING], "task_done", S.IDLE, None),               # succeeded, failed perception, cancelled
    ([*RUNNING], "pause", S.PAUSED, None),
    ([S.PAUSED], "resume", S.ACQUIRING, None),             # always re-perceive after a pause
    ([S.PAUSED], "task_done", S.IDLE, None),               # cancelled while paused
    ([S.IDLE], "calibrate", S.CALIBRATING, None),
    ([S.CALIBRATING], "calibration_done", S.IDLE, None),
    (_ANY_OPERATING, "fault", S.FAULT, None),
    (_ANY_OPERATING, "timeout", S.FAULT, None),
    ([S.BOOT], "fault", S.FAULT, None),
    ([*_ANY_OPERATING, S.FAULT, S.BOOT], "estop", S.ESTOP, None),
    ([S.ESTOP], "fault", S.ESTOP, None),                   # a fault while e-stopped stays ESTOP
    ([S.FAULT], "fault", S.FAULT, None),                   # further faults keep the first reason
    ([S.FAULT], "reset", S.CONNECTING, None),
    ([S.ESTOP], "reset", S.CONNECTING, "estop_clear"),
    (_ANY_LIVE, "shutdown", S.SHUTDOWN, None),
]


class InvalidTransition(Exception):
    """The event is not allowed in the current state (or its guard refused it)."""


@dataclass(frozen=True)
class Transition:
    source: State
    event: str
    target: State
    reason: str
    stamp: float


def _table() -> dict[tuple[State, str], tuple[State, str | None]]:
    table: dict[tuple[State, str], tuple[State, str | None]] = {}
    for sources, event, target, guard in TRANSITIONS:
        for s in sources:
            if (s, event) in table:
                raise AssertionError(f"duplicate transition {s}/{event}")
            table[(s, event)] = (target, guard)
    return table


TABLE = _table()
EVENTS = sorted({e for _, e, _, _ in TRANSITIONS})


class CellMachine:
    """Thread-safe cell state machine. Listeners get each Transition; a listener that raises sends
    the machine to FAULT (the error becomes the fault reason)."""

    def __init__(self, timeouts: dict[State, float] | None = None,
                 guards: dict[str, Callable[[], bool]] | None = None, clock: Callable[[], float] = time.monotonic):
        self._lock = threading.RLock()
        self._state = State.BOOT
        self._since = clock()
        self._clock = clock
        self.timeouts = dict(timeouts or {})
        self.guards = dict(guards or {})
        self.listeners: list[Callable[[Transition], None]] = []
        self.fault_reason = ""
        self.history: list[Transition] = []

    @classmethod
    def from_config(cls, timeouts_cfg, **kw) -> "CellMachine":
        return cls({s: getattr(timeouts_cfg, k) for s, k in WORKING_TIMEOUTS.items()}, **kw)

    @property
    def state(self) -> State:
        return self._state

    @property
    def since(self) -> float:
        return self._since

    def allowed(self, event: str) -> bool:
        return (self._state, event) in TABLE

    def fire(self, event: str, reason: str = "") -> State:
        """Apply an event; raises InvalidTransition when not allowed here."""
        with self._lock:
            key = (self._state, event)
            if key not in TABLE:
                if event not in EVENTS:
                    raise InvalidTransition(f"unknown event {event!r}")
                raise InvalidTransition(f"event {event!r} not allowed in state {self._state.value}")
            target, guard = TABLE[key]
            if guard is not None:
                check = self.guards.get(guard)
                if check is None or not check():
                    raise InvalidTransition(f"event {event!r} refused in {self._state.value}: {guard} is false")
            if self._state in LATCHED and target in LATCHED and event == "fault":
                return self._state    # keep the first reason
            tr = Transition(self._state, event, target, reason, time.time())
            self._state = target
            self._since = self._clock()
            if target in LATCHED:
                self.fault_reason = reason or event
            elif event == "reset":
                self.fault_reason = ""
            self.history.append(tr)
            del self.history[:-200]
        self._notify(tr)
        return self._state

    def try_fire(self, event: str, reason: str = "") -> bool:
        try:
            self.fire(event, reason)
            return True
        except InvalidTransition:
            return False

    def _notify(self, tr: Transition) -> None:
        for cb in list(self.listeners):
            try:
                cb(tr)
            except Exception as e:  # an error in any callback becomes a FAULT
                log.exception("state listener failed")
                if tr.target not in LATCHED and tr.target is not State.SHUTDOWN:
                    self.try_fire("fault", f"listener error on {tr.event}: {e}")

    def check_timeout(self) -> bool:
        """Fire ``timeout`` when the current working state has lasted longer than its limit."""
        with self._lock:
            limit = self.timeouts.get(self._state)
            if limit is None or self._clock() - self._since <= limit:
                return False
            state = self._state
        return self.try_fire("timeout", f"{state.value} exceeded its {limit:g} s timeout")

    def to_mermaid(self) -> str:
        """The declaration drawn as a Mermaid state diagram (docs)."""
        lines = ["stateDiagram-v2"]
        for sources, event, target, guard in TRANSITIONS:
            if len(sources) > 4:
                lines.append(f"    note right of {target.value}: {event} from any of {len(sources)} states")
                continue
            for s in sources:
                g = f" [{guard}]" if guard else ""
                lines.append(f"    {s.value} --> {target.value}: {event}{g}")
        return "\n".join(lines)
