"""Injected faults on the fake UR controller: protective stop, e-stop, silent peer, dropped and stalled links."""
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cellctl.drivers.base import SafetyState
from cellctl.drivers.robot.ur_rtde import URRobot
from cellctl.errors import DeviceFault, DeviceUnavailable, MotionRefused
from ur_fake import WORKSPACE, fake_factory, ur_config  # noqa: F401 (fixture)


def _long_move(robot):
    T = robot.tcp_pose()
    T[2, 3] -= 0.5
    return T


def test_protective_stop_during_move_fails_it_fast(fake_factory):
    fake = fake_factory("127.0.0.11")
    robot = URRobot("arm", ur_config(fake.host), WORKSPACE)
    robot.configure()
    robot.activate()
    try:
        err = {}

        def mover():
            try:
                robot.move_l(_long_move(robot), speed=0.1, accel=1.0)
            except Exception as e:  # the assertion is on the type below
                err["e"], err["t"] = e, time.monotonic()
        th = threading.Thread(target=mover)
        th.start()
        time.sleep(0.5)
        t_inject = time.monotonic()
        fake.inject("protective_stop")
        th.join(5)
        assert isinstance(err.get("e"), DeviceFault), err
        assert err["t"] - t_inject < 0.3         # a few RTDE periods (8 ms) plus IPC on a loaded machine
        assert robot.safety() == SafetyState.PROTECTIVE_STOP
        with pytest.raises(DeviceFault, match="protective stop"):
            robot.move_l(robot.tcp_pose())
        with pytest.raises(DeviceFault, match="not before"):
            robot.unlock_protective_stop()       # never before 5 s
        assert fake.status()["safety_mode"] == 3
    finally:
        robot.shutdown()


def test_automatic_unlock_after_delay_then_moves_again(fake_factory):
    fake = fake_factory("127.0.0.12")
    robot = URRobot("arm", ur_config(fake.host, auto_unlock_protective_stop=True, unlock_delay=5.0,
                                     max_auto_unlocks=1), WORKSPACE)
    robot.configure()
    robot.activate()
    try:
        fake.inject("protective_stop")
        t0 = time.monotonic()
        time.sleep(4.0)
        assert robot.safety() == SafetyState.PROTECTIVE_STOP      # not before 5 s
        while robot.safety() != SafetyState.NORMAL and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert time.monotonic() - t0 >= 5.0
        assert robot.safety() == SafetyState.NORMAL
        assert robot.status()["auto_unlocks"] == 1
        T = robot.tcp_pose()
        T[2, 3] -= 0.05
        robot.move_l(T, speed=0.25, accel=1.0)   # the control script was re-uploaded
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T[:3, 3]) < 1e-3
    finally:
        robot.shutdown()


def test_estop_is_never_cleared_remotely(fake_factory):
    fake = fake_factory("127.0.0.13")
    robot = URRobot("arm", ur_config(fake.host, auto_unlock_protective_stop=True, unlock_delay=5.0), WORKSPACE)
    robot.configure()
    robot.activate()
    try:
        fake.inject("estop")
        time.sleep(0.1)
        assert robot.safety() == SafetyState.ESTOP
        with pytest.raises(DeviceFault):
            robot.move_l(robot.tcp_pose())
        with pytest.raises(DeviceFault, match="never cleared remotely"):
            robot.unlock_protective_stop()
        time.sleep(5.5)                          # longer than the auto-unlock delay
        st = fake.status()
        assert st["safety_mode"] == 7 and st["robot_mode"] == 3   # still e-stopped, still powered off
        with pytest.raises(DeviceFault):
            robot.activate()                     # no remote power-on while the e-stop is latched
        # the operator releases the button; activating again powers on and moves
        fake.inject("estop_release")
        time.sleep(0.1)
        robot.activate()
        T = robot.tcp_pose()
        T[2, 3] -= 0.05
        robot.move_l(T, speed=0.25, accel=1.0)
        assert fake.status()["robot_mode"] == 7
    finally:
        robot.shutdown()


def test_connect_watchdog_against_silent_peer():
    host = "127.0.0.14"
    socks = []
    for port in (29999, 30004, 30003):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
        s.listen(4)          # accepts (kernel backlog) and never answers
        socks.append(s)
    try:
        robot = URRobot("arm", ur_config(host, connect_timeout=1.0), WORKSPACE)
        t = time.monotonic()
        with pytest.raises(DeviceUnavailable, match="did not answer"):
            robot.configure()
        assert time.monotonic() - t < 2.0
        robot.shutdown()
    finally:
        for s in socks:
            s.close()


SCENARIO = Path(__file__).with_name("ur_link_scenario.py")


def _scenario(fake, mode):
    # the driver runs in a child process, so that its clean exit (no abort, no segfault after the
    # lost link) is checked too
    out = subprocess.run([sys.executable, str(SCENARIO), fake.host, str(fake.control_port), mode],
                         capture_output=True, text=True, timeout=60)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    assert lines, out.stdout[-2000:] + out.stderr[-2000:]
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(lines[-1])


def test_stalled_controller_is_detected_and_link_recovers(fake_factory):
    fake = fake_factory("127.0.0.15")
    r = _scenario(fake, "stall")
    assert r["during_stall"]["connected"] is False
    assert r["move_during_stall"] == "DeviceUnavailable"
    assert r["after_stall"]["connected"]
    assert r["move_after_stall_err_mm"] < 1.0


def test_reconnect_after_dropped_connection(fake_factory):
    fake = fake_factory("127.0.0.16")
    r = _scenario(fake, "drop")
    assert r["after_drop"]["connected"] and r["after_drop"]["reconnects"] >= 1
    assert r["move_after_drop_err_mm"] < 1.0


def test_safeguard_stop_fails_the_move_and_clears_with_the_guard(fake_factory):
    fake = fake_factory("127.0.0.17")
    robot = URRobot("arm", ur_config(fake.host), WORKSPACE)
    robot.configure()
    robot.activate()
    try:
        T = robot.tcp_pose()
        T[2, 3] -= 0.3
        robot.move_l(T, speed=0.1, accel=1.0, wait=False)
        time.sleep(0.4)
        fake.inject("safeguard_stop")
        with pytest.raises(DeviceFault, match="safeguard"):
            robot.wait(3.0)
        assert robot.safety() == SafetyState.SAFEGUARD_STOP
        z_held = robot.tcp_pose()[2, 3]
        time.sleep(0.3)
        assert abs(robot.tcp_pose()[2, 3] - z_held) < 2e-3          # held, not moving
        with pytest.raises(MotionRefused, match="safeguard"):
            robot.move_l(T)                                         # a new command is refused, not sent
        fake.inject("safeguard_release")
        time.sleep(0.1)
        robot.stop()                                                # the held move is not resumed
        time.sleep(0.3)
        robot.move_l(T, speed=0.25, accel=1.0)
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T[:3, 3]) < 1e-3
    finally:
        robot.shutdown()


def test_ur10e_streams_at_500_hz_and_model_mismatch_is_refused(fake_factory):
    fake = fake_factory("127.0.0.18", model="ur10e")
    wrong = URRobot("arm", ur_config(fake.host, model="ur10"), WORKSPACE)
    with pytest.raises(DeviceFault, match="does not match"):
        wrong.configure()
    wrong.shutdown()
    robot = URRobot("arm", ur_config(fake.host, model="ur10e"), WORKSPACE)
    robot.configure()
    try:
        r = robot._receive()
        seen, t_end = set(), time.monotonic() + 0.5
        while time.monotonic() < t_end:
            seen.add(round(r.getTimestamp(), 6))
            time.sleep(0.0005)
        steps = np.diff(sorted(seen))
        assert steps.min() == pytest.approx(0.002, abs=1e-6)       # one 500 Hz period (CB3: 8 ms)
        robot.activate()
        q = robot.joints()
        q[5] += 0.5
        robot.move_j(q, speed=1.0, accel=2.0)
        np.testing.assert_allclose(robot.joints(), q, atol=1e-6)
    finally:
        robot.shutdown()


def test_cli_inject_reaches_the_fake(fake_factory, capsys):
    from cellctl.drivers.sim.ur_controller import main
    fake = fake_factory("127.0.0.19")
    assert main(["--host", fake.host, "--control-port", str(fake.control_port), "--inject", "protective_stop"]) == 0
    assert json.loads(capsys.readouterr().out)["status"]["safety_mode"] == 3
    assert main(["--host", fake.host, "--inject", "status"]) == 2          # no control port given
