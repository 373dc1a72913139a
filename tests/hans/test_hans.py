"""Han's driver against the fake Han's controller over real TCP sockets."""
from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from arm_properties import (BAD_TARGETS, check_error_during_move, check_estop_during_move, check_move_l_timing,
                            check_joint_path_leaving_workspace_refused, check_linear_path_leaving_cone_refused,
                            check_random_targets_stay_in_workspace, check_refused_target_never_sent,
                            check_stop_from_another_thread, free_port, offset)

from cellctl.config import HansConfig, MotionLimits, WorkspaceConfig
from cellctl.drivers.base import SafetyState
from cellctl.drivers.robot import hans as H
from cellctl.drivers.robot.hans import HansRobot
from cellctl.drivers.sim.hans_controller import HansControllerSim, HansServer
from cellctl.errors import DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.geometry import hans_pose_to_T
from cellctl.procs import child_env

WS = WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0, cone_axis=[0, 0, -1])


@pytest.fixture
def server():
    srv = HansServer(HansControllerSim(arms=2)).start()
    yield srv
    srv.close()


def make(server, rid=0, **kw) -> HansRobot:
    cfg = HansConfig(type="hans", port=server.port, robot_id=rid, reply_timeout=kw.pop("reply_timeout", 2.0),
                     poll_period=0.01, **kw)
    return HansRobot(f"arm{rid}", cfg, workspace=WS)


@pytest.fixture
def robot(server):
    r = make(server)
    r.configure()
    r.activate()
    yield r
    r.shutdown()


def sim_state(server, rid=0):
    """Joints (deg), pose (mm, deg) and accepted motion count, as the fake itself sees them."""
    vals = server.sim.handle(f"SimState,{rid},").rstrip(";").split(",")[2:-1]
    v = [float(x) for x in vals]
    return np.array(v[:6]), np.array(v[6:12]), int(v[12])


class HansProbe:
    """What the fake Han's controller saw of arm ``rid`` (see arm_properties)."""

    def __init__(self, server, rid=0):
        self.server, self.rid = server, rid

    def motions(self) -> int:
        return sim_state(self.server, self.rid)[2]

    def snapshot(self):
        q, pose, _ = sim_state(self.server, self.rid)
        return q, pose, self.server.sim.log.count("WayPoint")

    def assert_unchanged(self, snapshot) -> None:
        q_before, pose_before, waypoints = snapshot
        q_after, pose_after, _ = sim_state(self.server, self.rid)
        assert np.allclose(q_before, q_after) and np.allclose(pose_before, pose_after)
        assert self.server.sim.log.count("WayPoint") == waypoints

    def requested(self) -> list:
        return self.server.sim.arms[self.rid].requested


def test_bring_up_sequence_reaches_standby(server):
    r = make(server)
    r.configure()
    assert r.status()["fsm"] == "Disable"
    with pytest.raises(DeviceUnavailable):
        r.move_l(r.tcp_pose())           # not activated yet: refused, nothing sent
    r.activate()
    assert r.status()["fsm"] == "StandBy"
    assert r.safety() is SafetyState.NORMAL
    log = [c for c in server.sim.log if not c.startswith("Read")]
    assert log[:5] == ["ConnectToBox", "Electrify", "StartMaster", "GrpReset", "GrpPowerOn"]
    assert sim_state(server)[2] == 0
    r.shutdown()


def test_move_l_reaches_target_in_trapezoid_time(robot, server):
    T1 = offset(robot.tcp_pose(), 0.10, 0.05, -0.10)      # a 0.15 m path
    check_move_l_timing(robot, T1, speed=0.25, accel=1.0)
    _, pose, n = sim_state(server)
    assert n == 1 and np.allclose(hans_pose_to_T(pose)[:3, 3], T1[:3, 3], atol=1e-4)


def test_move_j_reaches_joints(robot):
    q1 = robot.joints() + np.radians([20, -10, 10, 5, 0, 30])
    t = time.monotonic()
    robot.move_j(q1, speed=1.0, accel=3.0)
    took = time.monotonic() - t
    assert np.max(np.abs(robot.joints() - q1)) < 1e-5
    big = math.radians(30)
    assert took > big / 1.0                # 30 deg at 1 rad/s cannot be faster than 0.52 s
    assert took < 3.0


def test_linear_move_path_is_straight(robot):
    T0 = robot.tcp_pose()
    T1 = offset(T0, 0.15, 0.0, 0.0)
    robot.move_l(T1, speed=0.3, accel=1.5, wait=False)
    samples = []
    while robot.is_moving():
        samples.append(robot.tcp_pose()[:3, 3])
        time.sleep(0.03)
    assert len(samples) > 5
    s = np.array(samples)
    assert np.max(np.abs(s[:, 1:] - T0[:3, 3][1:])) < 1e-4        # stays on the x line
    assert np.all(np.diff(s[:, 0]) >= -1e-9)                       # monotone along x


@pytest.mark.parametrize("make_target", BAD_TARGETS.values(), ids=BAD_TARGETS.keys())
def test_workspace_refusal_is_never_sent(robot, server, make_target):
    check_refused_target_never_sent(robot, HansProbe(server), make_target)


def test_joint_target_outside_workspace_refused(robot, server):
    q = robot.joints().copy()
    q[1] += math.radians(80)                # swings the tool down through the floor / sideways
    with pytest.raises(MotionRefused):
        robot.move_j(q, speed=1.0, accel=2.0)
    assert sim_state(server)[2] == 0


def test_joint_move_sweeping_out_of_workspace_refused(robot, server):
    check_joint_path_leaving_workspace_refused(robot, HansProbe(server))


def test_linear_move_tilting_out_of_cone_refused(robot, server):
    check_linear_path_leaving_cone_refused(robot, HansProbe(server))


def test_speed_over_cap_and_bad_input_refused(server):
    r = make(server, limits=MotionLimits(max_speed_l=0.5, max_accel_l=2.0, max_speed_j=1.0, max_accel_j=3.0))
    r.configure()
    r.activate()
    T = offset(r.tcp_pose(), dz=-0.05)
    with pytest.raises(MotionRefused, match="over the cap"):
        r.move_l(T, speed=0.8)
    with pytest.raises(MotionRefused):
        r.move_l(T, speed=float("nan"))
    with pytest.raises(MotionRefused, match="over the cap"):
        r.move_j(r.joints(), speed=2.0)
    with pytest.raises(MotionRefused):
        r.move_j([0, 0, 0], speed=0.5)
    with pytest.raises(MotionRefused):
        r.move_j([0, 0, 0, 0, float("inf"), 0], speed=0.5)
    assert sim_state(server)[2] == 0
    r.shutdown()


def test_controller_refusal_unreachable(robot, server):
    ws_far = WorkspaceConfig(min=[-3, -3, -3], max=[3, 3, 3])
    robot.workspace = ws_far
    with pytest.raises(MotionRefused, match=str(H.ERR_UNREACHABLE)):
        robot.move_l(offset(robot.tcp_pose(), dx=2.0), speed=0.2)
    assert sim_state(server)[2] == 0
    assert robot.safety() is SafetyState.NORMAL


def test_estop_during_move_faults_and_blocks_bring_up(robot, server):
    check_estop_during_move(robot, lambda: server.sim.handle("SimFault,0,estop,"),
                            lambda: server.sim.handle("SimFault,0,estop_release,"), match="EmergencyStop")


def test_safety_guard_and_error_codes(robot, server):
    server.sim.handle("SimFault,0,guard,")
    assert robot.safety() is SafetyState.SAFEGUARD_STOP
    with pytest.raises(DeviceFault, match="safety guard"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.05))
    server.sim.handle("SimFault,0,guard_release,")
    assert robot.safety() is SafetyState.NORMAL

    server.sim.handle("SimFault,0,error,10053,3,")
    assert robot.safety() is SafetyState.FAULT
    with pytest.raises(H.HansMotionFailed) as e:
        robot.move_l(offset(robot.tcp_pose(), dz=-0.05))
    assert e.value.code == 10053
    st = robot.read_state()
    assert st["error_code"] == 10053 and st["error_axis"] == 3
    robot.reset()
    assert robot.safety() is SafetyState.NORMAL
    robot.move_l(offset(robot.tcp_pose(), dz=-0.05), speed=0.3)

    server.sim.handle("SimFault,0,collision,")
    assert robot.safety() is SafetyState.PROTECTIVE_STOP
    with pytest.raises(H.HansMotionFailed, match="CollisionStop"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.05))
    robot.reset()
    assert robot.safety() is SafetyState.NORMAL


def test_error_during_move_reports_code(robot, server):
    e = check_error_during_move(robot, lambda: server.sim.handle("SimFault,0,error,20211,2,"),
                                H.HansMotionFailed, 20211)
    assert e.fsm == H.FSM_ERROR


def test_stop_during_move_from_another_thread(robot, server):
    check_stop_from_another_thread(robot, H.HansMotionFailed, still_tol=1e-9)


def test_interrupt_and_continue(robot):
    T1 = offset(robot.tcp_pose(), 0.15, 0.0, 0.0)
    done = threading.Event()
    errors = []

    def mover():
        try:
            robot.move_l(T1, speed=0.3, accel=1.5)
        except Exception as e:  # noqa: BLE001
            errors.append(e)
        done.set()

    threading.Thread(target=mover).start()
    time.sleep(0.2)
    robot.pause()
    assert robot.read_fsm() == H.FSM_HOLDING
    time.sleep(0.4)
    assert not done.is_set()                # a held motion keeps the blocking move waiting
    robot.resume()
    assert done.wait(3.0) and not errors
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4


def test_lost_connection_is_unavailable_then_reconnects(robot, server):
    server.sim.handle("SimFault,0,drop,")
    time.sleep(0.1)
    with pytest.raises(DeviceUnavailable):
        robot.tcp_pose()
    assert robot.status()["connected"] is False
    robot.configure()
    assert robot.safety() is SafetyState.NORMAL


def test_drop_during_move_is_unavailable(robot, server):
    threading.Timer(0.2, lambda: server.sim.handle("SimFault,0,drop,")).start()
    with pytest.raises(DeviceUnavailable):
        robot.move_l(offset(robot.tcp_pose(), 0.2, 0, 0), speed=0.2)


def test_silent_controller_times_out(server):
    r = make(server, reply_timeout=0.3)
    r.configure()
    server.sim.hang.set()
    t = time.monotonic()
    with pytest.raises(DeviceUnavailable, match="no reply"):
        r.read_state()
    assert time.monotonic() - t < 2.0
    t = time.monotonic()
    r.shutdown()                              # never raises, does not hang
    assert time.monotonic() - t < 2.0


def test_trickling_controller_times_out():
    """A peer that keeps sending bytes but never ends a reply (no ';') gives no reply:
    DeviceUnavailable within the reply timeout, not a read that waits for ever."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    stop = threading.Event()

    def trickle(conn):
        with conn:
            try:
                while not stop.wait(0.05):
                    conn.sendall(b"R")
            except OSError:
                pass

    def serve():
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            threading.Thread(target=trickle, args=(conn,), daemon=True).start()

    threading.Thread(target=serve, daemon=True).start()
    outcome = []

    def bring_up():
        r = HansRobot("x", HansConfig(type="hans", port=srv.getsockname()[1], reply_timeout=0.5))
        t = time.monotonic()
        try:
            r.configure()
        except Exception as e:  # noqa: BLE001 - the outcome is checked below
            outcome.append((e, time.monotonic() - t))
        r.shutdown()

    th = threading.Thread(target=bring_up, daemon=True)
    th.start()
    th.join(30.0)                       # generous: the request must end, not hang (CI load is unknown)
    hung = th.is_alive()
    stop.set()
    srv.close()
    th.join(5.0)
    assert not hung, "the request was still waiting for its reply after 30 s"
    assert outcome and isinstance(outcome[0][0], DeviceUnavailable), outcome
    assert "no reply" in str(outcome[0][0]) and outcome[0][1] < 20.0    # reply_timeout 0.5 s


def test_connection_refused_is_unavailable():
    r = HansRobot("x", HansConfig(type="hans", port=free_port(), connect_timeout=0.5))
    with pytest.raises(DeviceUnavailable):
        r.configure()


def test_two_arms_move_independently(server):
    a0, a1 = make(server, 0), make(server, 1)
    for a in (a0, a1):
        a.configure()
        a.activate()
    p0 = sim_state(server, 0)[1]
    T1 = offset(a1.tcp_pose(), 0.05, 0.05, -0.05)
    a1.move_l(T1, speed=0.3)
    assert np.linalg.norm(a1.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4
    assert np.allclose(sim_state(server, 0)[1], p0)
    assert sim_state(server, 0)[2] == 0 and sim_state(server, 1)[2] == 1
    # both arms at once, each from its own thread
    T0b, T1b = offset(a0.tcp_pose(), 0.05, 0, -0.05), offset(a1.tcp_pose(), -0.05, 0, 0)
    th = threading.Thread(target=a1.move_l, args=(T1b,), kwargs={"speed": 0.2})
    th.start()
    a0.move_l(T0b, speed=0.2)
    th.join(5)
    assert np.linalg.norm(a0.tcp_pose()[:3, 3] - T0b[:3, 3]) < 1e-4
    assert np.linalg.norm(a1.tcp_pose()[:3, 3] - T1b[:3, 3]) < 1e-4
    server.sim.handle("SimFault,1,error,30001,")
    assert a1.safety() is SafetyState.FAULT and a0.safety() is SafetyState.NORMAL
    server.sim.handle("SimFault,0,estop,")                 # an e-stop stops the whole box
    assert a0.safety() is SafetyState.ESTOP and a1.safety() is SafetyState.ESTOP
    a0.shutdown()
    a1.shutdown()


def test_unknown_command_gets_errorcmd(server, robot):
    with socket.create_connection(("127.0.0.1", server.port), timeout=1) as s:
        s.sendall(b"NoSuchCommand,0,;")
        assert s.recv(100) == b"errorcmd;"
        s.sendall(b"ReadCurFSM,5,;")
        assert s.recv(100) == f"ReadCurFSM,Fail,{H.ERR_BAD_ROBOT_ID},;".encode()
    with pytest.raises(DeviceFault, match="errorcmd"):
        robot._request("NoSuchCommand")
    assert robot.safety() is SafetyState.NORMAL


def test_cli_prints_port_and_serves():
    p = subprocess.Popen([sys.executable, "-m", "cellctl", "sim", "hans", "--port", "0"], env=child_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline().split()
        assert line[0] == "PORT"
        assert p.stdout.readline().strip() == "READY"
        r = HansRobot("cli", HansConfig(type="hans", port=int(line[1])), workspace=WS)
        r.configure()
        r.activate()
        assert r.safety() is SafetyState.NORMAL
        with socket.create_connection(("127.0.0.1", int(line[1])), timeout=2) as s:    # fault injection
            s.sendall(b"SimFault,0,estop,;")
            assert s.recv(100) == b"SimFault,OK,;"
        assert r.safety() is SafetyState.ESTOP
        r.shutdown()
    finally:
        p.terminate()
        assert p.wait(5) == 0


def test_random_targets_never_command_outside_workspace(robot, server):
    """Property: of 10,000 random targets (random position, orientation, some NaN), every one
    the fake received lies in the workspace, and every refused one left the arm untouched."""
    def spoil(T, i):
        T[i % 3, 3] = np.nan

    check_random_targets_stay_in_workspace(robot, HansProbe(server), seed=11, corrupt_every=97, corrupt=spoil)
