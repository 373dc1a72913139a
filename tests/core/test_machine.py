"""The cell state machine: every declared transition works, forbidden ones raise, latches hold."""
import pytest

from cellctl.machine import EVENTS, LATCHED, TABLE, CellMachine, InvalidTransition, State

S = State


def machine_in(state: State, **kw) -> CellMachine:
    m = CellMachine(**kw)
    m._state = state
    return m


@pytest.mark.parametrize("source,event", sorted(TABLE, key=lambda k: (k[0].value, k[1])))
def test_every_allowed_transition(source, event):
    target, guard = TABLE[(source, event)]
    m = machine_in(source, guards={"estop_clear": lambda: True})
    assert m.fire(event, "why") == target


def test_forbidden_transitions_raise_and_keep_state():
    forbidden = [(S.BOOT, "start_task"), (S.IDLE, "acquired"), (S.FAULT, "start_task"), (S.FAULT, "connected"),
                 (S.ESTOP, "connected"), (S.ESTOP, "start_task"), (S.FAULT, "resume"), (S.SHUTDOWN, "reset"),
                 (S.EXECUTING, "start_task"), (S.CONNECTING, "start_task"), (S.PAUSED, "step_done"),
                 (S.IDLE, "resume"), (S.CALIBRATING, "start_task")]
    for state, event in forbidden:
        m = machine_in(state)
        with pytest.raises(InvalidTransition):
            m.fire(event)
        assert m.state is state


def test_unknown_event_raises():
    with pytest.raises(InvalidTransition, match="unknown event"):
        CellMachine().fire("teleport")


def test_latched_states_leave_only_through_connecting():
    for latched in LATCHED:
        outs = {TABLE[(latched, e)][0] for e in EVENTS if (latched, e) in TABLE}
        assert outs <= {S.CONNECTING, S.SHUTDOWN, S.ESTOP, S.FAULT}
        assert not any(TABLE[(latched, e)][0] in (S.IDLE, S.ACQUIRING, S.PERCEIVING, S.EXECUTING)
                       for e in EVENTS if (latched, e) in TABLE)


def test_estop_reset_needs_the_robot_clear():
    clear = {"v": False}
    m = machine_in(S.ESTOP, guards={"estop_clear": lambda: clear["v"]})
    with pytest.raises(InvalidTransition, match="estop_clear"):
        m.fire("reset")
    assert m.state is S.ESTOP
    clear["v"] = True
    assert m.fire("reset") is S.CONNECTING


def test_fault_keeps_first_reason():
    m = machine_in(S.EXECUTING)
    m.fire("fault", "protective stop")
    m.fire("fault", "something later")
    assert m.state is S.FAULT and m.fault_reason == "protective stop"


def test_every_working_state_times_out_to_fault():
    t = {"now": 0.0}
    from cellctl.config import TimeoutsConfig
    m = CellMachine.from_config(TimeoutsConfig(), clock=lambda: t["now"])
    for st in (S.CONNECTING, S.ACQUIRING, S.PERCEIVING, S.EXECUTING, S.CALIBRATING, S.PAUSED):
        m._state, m._since = st, t["now"]
        assert st in m.timeouts
        assert not m.check_timeout()
        t["now"] += m.timeouts[st] + 1
        assert m.check_timeout()
        assert m.state is S.FAULT and "timeout" in m.fault_reason
        m.fire("reset")


def test_listener_error_becomes_fault():
    m = CellMachine()

    def bad(tr):
        if tr.target is S.IDLE:
            raise RuntimeError("boom")
    m.listeners.append(bad)
    m.fire("configured")
    m.fire("connected")
    assert m.state is S.FAULT and "boom" in m.fault_reason


def test_depalletize_cycle_path():
    m = CellMachine()
    for e in ["configured", "connected", "start_task", "acquired", "perceived", "step_done", "acquired",
              "perceived", "task_done"]:
        m.fire(e)
    assert m.state is S.IDLE
