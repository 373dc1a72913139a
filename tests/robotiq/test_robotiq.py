"""Robotiq 2F-85 driver against the fake gripper over a pty and over socket:// (Modbus RTU)."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from cellctl.config import ConfigError, RobotiqConfig, parse_config
from cellctl.drivers.gripper.robotiq_rtu import RobotiqFault, RobotiqGripper
from cellctl.drivers.sim.robotiq import (FLT_NOT_ACTIVATED, FLT_OVER_TEMPERATURE, FLT_OVERCURRENT, SIM_FAULT_ADDR,
                                         SIM_OBJECT_ADDR, PtyServer, RobotiqSim, TcpServer)
from cellctl.errors import DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.procs import child_env

ACT_TIME = 0.2


@pytest.fixture
def sim():
    return RobotiqSim(activation_time=ACT_TIME)


@pytest.fixture
def pty(sim):
    srv = PtyServer(sim).start()
    yield srv
    srv.close()


def gripper(port: str, **kw) -> RobotiqGripper:
    return RobotiqGripper("gripper", RobotiqConfig(type="robotiq_rtu", port=port, poll_period=0.01, **kw))


@pytest.fixture
def active(pty):
    g = gripper(pty.path)
    g.configure()
    g.activate()
    yield g
    g.shutdown()


def test_activation_over_pty(pty, sim):
    g = gripper(pty.path)
    g.configure()
    assert g.read_status()["gSTA"] == 0
    t = time.monotonic()
    g.activate()
    assert time.monotonic() - t >= ACT_TIME
    st = g.read_status()
    assert st["gACT"] == 1 and st["gSTA"] == 3 and st["gFLT"] == 0
    writes = sim.writes
    g.activate()                               # already active: nothing written
    assert sim.writes == writes
    g.shutdown()


def test_grip_on_object_is_holding(active, sim):
    sim.object_width_mm = 42.0
    t = time.monotonic()
    res = active.grip()
    took = time.monotonic() - t
    assert res.holding
    assert abs(sim.width_mm() - 42.0) < 0.5
    assert abs(active.status()["width_m"] - 0.042) < 0.001
    assert took >= (85.0 - 42.0) / 150.0 * 0.9          # never faster than full speed
    assert active.holding()
    active.open()
    assert not active.holding()
    assert sim.width_mm() == pytest.approx(85.0)


def test_grip_on_nothing_is_not_holding(active, sim):
    sim.object_width_mm = None
    res = active.grip()
    assert not res.holding and "nothing" in res.detail
    assert sim.width_mm() < 0.5
    assert not active.holding()


def test_grip_force_newtons_and_refusal(active, sim):
    sim.object_width_mm = 30.0
    active.grip(force=235.0)
    assert sim.out[2] & 0xFF == 255
    active.open()
    active.grip(force=20.0)
    assert sim.out[2] & 0xFF == 0
    writes = sim.writes
    for bad in (500.0, -1.0, float("nan")):
        with pytest.raises(MotionRefused):
            active.grip(force=bad)
    with pytest.raises(MotionRefused):
        active.move_to(300)
    assert sim.writes == writes                     # refused before anything was sent
    assert active.holding()                         # and the gripper stays usable


def test_slow_speed_takes_longer(active, sim):
    sim.object_width_mm = None
    t = time.monotonic()
    active.move_to(60, speed=0)                     # 22 mm at 20 mm/s
    slow = time.monotonic() - t
    active.open()
    t = time.monotonic()
    active.move_to(60, speed=255)                   # 22 mm at 150 mm/s
    fast = time.monotonic() - t
    assert slow >= 22.0 / 20.0 * 0.9 and slow > fast           # 22 mm cannot take less at 20 mm/s


@pytest.mark.parametrize("code", [FLT_OVERCURRENT, FLT_OVER_TEMPERATURE])
def test_fault_codes_raise_device_fault(active, sim, code):
    sim.inject_fault(code)
    with pytest.raises(RobotiqFault) as e:
        active.grip()
    assert e.value.code == code and f"0x{code:02X}" in str(e.value)
    with pytest.raises(DeviceFault):
        active.holding()
    sim.inject_fault(None)
    assert not active.holding()


def test_action_without_activation_reports_fault(pty, sim):
    g = gripper(pty.path)
    g.configure()
    with pytest.raises(DeviceUnavailable, match="not activated"):
        g.grip()
    assert sim.writes == 0
    g._write(0x08, 255, 255, 100)                   # rGTO without rACT, as a misbehaving client would
    with pytest.raises(RobotiqFault) as e:
        g.holding()
    assert e.value.code == FLT_NOT_ACTIVATED
    g.activate()                                     # activation clears it
    assert not g.holding()
    g.shutdown()


def test_socket_url_and_lost_connection(sim):
    srv = TcpServer(sim).start()
    try:
        g = gripper(f"socket://127.0.0.1:{srv.port}")
        g.configure()
        g.activate()
        sim.object_width_mm = 50.0
        assert g.grip().holding
        srv.drop_clients()
        time.sleep(0.05)
        with pytest.raises(DeviceUnavailable):
            g.holding()
        assert g.status()["connected"] is False
        g.configure()                               # reconnect
        assert g.holding()
        g.shutdown()
    finally:
        srv.close()


def test_silent_gripper_times_out(active, sim):
    sim.silent = True
    t = time.monotonic()
    with pytest.raises(DeviceUnavailable):
        active.holding()
    assert time.monotonic() - t < 3.0


def test_wrong_device_id_gets_no_reply(pty):
    g = gripper(pty.path, device_id=3, reply_timeout=0.2)
    with pytest.raises(DeviceUnavailable):
        g.configure()


def test_missing_device_and_bad_url():
    g = gripper("/dev/does-not-exist-robotiq")
    with pytest.raises(DeviceUnavailable, match="does not exist"):
        g.configure()
    with pytest.raises(ConfigError) as e:
        parse_config("gripper:\n  type: robotiq_rtu\n  port: sockt//127.0.0.1\n")
    assert "gripper.port" in str(e.value) and ":3" in str(e.value)


def _spawn(args):
    return subprocess.Popen([sys.executable, "-m", "cellctl", "sim", "robotiq", *args], env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("mode", ["pty", "listen"])
def test_cli_fake(mode):
    args = ["--pty"] if mode == "pty" else ["--listen", "127.0.0.1:0"]
    p = _spawn(args + ["--object-width", "60", "--activation-time", "0.1"])
    try:
        kind, value = p.stdout.readline().split()
        assert p.stdout.readline().strip() == "READY"
        if mode == "pty":
            assert kind == "PTY" and os.path.exists(value)
            port = value
        else:
            assert kind == "PORT"
            port = f"socket://127.0.0.1:{value}"
        g = gripper(port)
        g.configure()
        g.activate()
        res = g.grip()
        assert res.holding
        assert abs(g.status()["width_m"] - 0.060) < 0.001
        # the fake's sim-only control registers: raise an overcurrent fault from outside
        g._client.write_register(SIM_FAULT_ADDR, FLT_OVERCURRENT, device_id=9)
        with pytest.raises(RobotiqFault, match="0x0E"):
            g.holding()
        g._client.write_register(SIM_FAULT_ADDR, 0, device_id=9)
        g._client.write_register(SIM_OBJECT_ADDR, 0xFFFF, device_id=9)     # take the object away
        g.open()
        assert not g.grip().holding
        g.shutdown()
    finally:
        p.terminate()
        assert p.wait(5) == 0
