"""Generic Modbus robot driver against the pymodbus simulator that implements the register map."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from arm_properties import (BAD_TARGETS, check_error_during_move, check_estop_during_move, check_move_l_timing,
                            check_joint_path_leaving_workspace_refused, check_linear_path_leaving_cone_refused,
                            check_random_targets_stay_in_workspace, check_refused_target_never_sent,
                            check_stop_from_another_thread, free_port, offset)

from cellctl.config import ConfigError, ModbusRobotConfig, WorkspaceConfig
from cellctl.drivers.base import SafetyState
from cellctl.drivers.robot.modbus import (HandshakeTimeout, ModbusMotionFailed, ModbusRobot, load_register_map,
                                          parse_register_map)
from cellctl.drivers.sim.modbus_robot import ModbusRobotServer, ModbusRobotSim
from cellctl.errors import DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.procs import child_env

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "config" / "examples" / "hans_plc_map.yaml"
WS = WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0)


def example_data() -> dict:
    return yaml.safe_load(EXAMPLE.read_text())


def write_map(tmp_path, data: dict) -> Path:
    p = tmp_path / "map.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def start(map_path: Path, **cfg_kw):
    sim = ModbusRobotSim(load_register_map(map_path))
    srv = ModbusRobotServer(sim).start()
    cfg = ModbusRobotConfig(type="modbus", port=srv.port, register_map=str(map_path), poll_period=0.01,
                            timeout=cfg_kw.pop("timeout", 1.5), **cfg_kw)
    return sim, srv, ModbusRobot("plc_arm", cfg, workspace=WS)


@pytest.fixture
def cell():
    sim, srv, robot = start(EXAMPLE)
    robot.configure()
    robot.activate()
    yield sim, srv, robot
    robot.shutdown()
    srv.close()


class ModbusProbe:
    """What the simulated PLC saw (see arm_properties): motions started, the words the client
    wrote (the heartbeat register aside: it keeps ticking) and the arm's joints."""

    def __init__(self, sim):
        self.sim = sim
        self.heartbeat = sim.map.registers[sim.map.heartbeat.reg].address

    def motions(self) -> int:
        return self.sim.starts

    def _written(self) -> dict:
        return {a: v for a, v in self.sim.holding.items() if a != self.heartbeat}

    def snapshot(self):
        return self._written(), self.sim.q.copy()

    def assert_unchanged(self, snapshot) -> None:
        written, q = snapshot
        assert self._written() == written
        assert np.allclose(self.sim.q, q)

    def requested(self) -> list:
        return self.sim.requested


# ---------------------------------------------------------------- map validation and codec
def test_example_map_is_valid():
    m = load_register_map(EXAMPLE)
    assert m.read_runs() == [(0, 3), (10, 24)]
    assert m.heartbeat is not None and m.kinematics is not None


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["flags"]["busy"].update(register="status_wrd"), "unknown register 'status_wrd'"),
    (lambda d: d["pose"]["target"].__setitem__(2, "act_z"), "must have access write"),
    (lambda d: d["registers"]["speed_l"].update(unit="deg/s"), "expected a unit of speed_l"),
    (lambda d: d["registers"]["tgt_y"].update(address=111), "overlaps"),
    (lambda d: d["registers"]["act_x"].update(unit="furlong"), "unknown unit"),
    (lambda d: d["registers"]["act_x"].update(type="float64"), "act_x.type"),
    (lambda d: d["heartbeat"].update(period=0.8), "at most half"),
    (lambda d: d["commands"].update(stop=1), "distinct"),
    (lambda d: d.update(colour="red"), "unknown key"),
    (lambda d: d["flags"]["error"].update(register="act_x"), "must be an integer type"),
])
def test_map_validation_errors_are_clear(edit, message):
    data = example_data()
    edit(data)
    text = yaml.safe_dump(data, sort_keys=False)
    with pytest.raises(ConfigError) as e:
        parse_register_map(text, "site.yaml")
    assert message in str(e.value)
    assert str(e.value).startswith("site.yaml:")


def test_validation_error_names_the_line():
    text = EXAMPLE.read_text().replace("busy:      {register: status_word", "busy:      {register: nope")
    with pytest.raises(ConfigError) as e:
        parse_register_map(text, "site.yaml")
    line = next(i + 1 for i, s in enumerate(text.splitlines()) if s.strip().startswith("busy:"))
    assert f"site.yaml:{line}: flags.busy" in str(e.value)


@pytest.mark.parametrize("byte_order, word_order, words", [
    ("big", "big", [0x3F80, 0x0000]), ("big", "little", [0x0000, 0x3F80]),
    ("little", "big", [0x803F, 0x0000]), ("little", "little", [0x0000, 0x803F]),
])
def test_float32_byte_and_word_order(byte_order, word_order, words):
    data = example_data()
    data["byte_order"], data["word_order"] = byte_order, word_order
    data["registers"]["tgt_x"]["unit"] = "m"
    m = parse_register_map(yaml.safe_dump(data))
    assert m.encode("tgt_x", 1.0) == words
    assert m.decode("tgt_x", words) == 1.0


def test_int_types_scale_and_range():
    m = load_register_map(EXAMPLE)
    w = m.encode("tgt_j1", np.radians(-123.456))                 # int32, 0.001 deg
    assert m.decode_raw("tgt_j1", w) == -123456
    assert m.decode("tgt_j1", w) == pytest.approx(np.radians(-123.456), abs=1e-8)
    assert m.encode("speed_l", 0.25) == [250]                    # uint16 mm/s
    with pytest.raises(ValueError, match="range"):
        m.encode("speed_l", -0.1)
    with pytest.raises(ValueError, match="range"):
        m.encode("speed_l", 70.0)


# ---------------------------------------------------------------- motion over the simulator
def test_bring_up_and_state():
    sim, srv, robot = start(EXAMPLE)
    try:
        robot.configure()
        assert robot.status()["ready"] is False
        with pytest.raises(DeviceUnavailable, match="not ready"):
            robot.move_l(offset(robot.tcp_pose(), dz=-0.05))
        assert sim.starts == 0
        robot.activate()
        assert robot.status()["ready"] and robot.safety() is SafetyState.NORMAL
        assert np.allclose(np.degrees(robot.joints()), [0, -90, 90, -90, -90, 0], atol=1e-3)
    finally:
        robot.shutdown()
        srv.close()


def test_move_l_and_move_j_reach_targets(cell):
    sim, _, robot = cell
    check_move_l_timing(robot, offset(robot.tcp_pose(), 0.10, 0.0, -0.10), speed=0.2, accel=1.0)
    q1 = robot.joints() + np.radians([10, 5, -5, 0, 10, 20])
    robot.move_j(q1, speed=1.0, accel=3.0)
    assert np.max(np.abs(robot.joints() - q1)) < 1e-4
    assert sim.starts == 2 and robot.status()["done"]


@pytest.mark.parametrize("variant", ["little_endian", "input_table"])
def test_other_encodings_end_to_end(tmp_path, variant):
    data = example_data()
    if variant == "little_endian":
        data["byte_order"] = data["word_order"] = "little"
    else:
        data["status_table"] = "input"
    sim, srv, robot = start(write_map(tmp_path, data))
    try:
        robot.configure()
        robot.activate()
        T1 = offset(robot.tcp_pose(), 0.05, 0.05, -0.05)
        robot.move_l(T1, speed=0.3, accel=2.0)
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4
        assert np.linalg.norm(sim.pose()[:3, 3] - T1[:3, 3]) < 1e-4
    finally:
        robot.shutdown()
        srv.close()


@pytest.mark.parametrize("target", BAD_TARGETS.values(), ids=BAD_TARGETS.keys())
def test_workspace_refusal_writes_nothing(cell, target):
    sim, _, robot = cell
    check_refused_target_never_sent(robot, ModbusProbe(sim), target, settle=0.05, after_dz=-0.03, after_speed=0.3)


def test_bad_joint_targets_and_speeds_refused(cell):
    sim, _, robot = cell
    q = robot.joints()
    with pytest.raises(MotionRefused, match="over the cap"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.05), speed=5.0)
    with pytest.raises(MotionRefused, match="joint 3"):
        robot.move_j(q + np.radians([0, 0, 100, 0, 0, 0]), speed=0.5)
    bad = q.copy()
    bad[1] += np.radians(80)                                   # tool through the floor
    with pytest.raises(MotionRefused, match="outside workspace|allowed direction"):
        robot.move_j(bad, speed=0.5)
    with pytest.raises(MotionRefused):
        robot.move_j([1, 2, 3], speed=0.5)
    assert sim.starts == 0


def test_joint_move_sweeping_out_of_workspace_refused(cell):
    sim, _, robot = cell
    check_joint_path_leaving_workspace_refused(robot, ModbusProbe(sim))


def test_linear_move_tilting_out_of_cone_refused(cell):
    sim, _, robot = cell
    check_linear_path_leaving_cone_refused(robot, ModbusProbe(sim))


def test_plc_acting_a_scan_later_is_waited_for(cell):
    """A PLC that acts on a command on its next scan (here 100 ms later) still shows the last
    motion's done right after the start: that done acknowledges nothing, so each move returns
    with the arm at its new target, and a move to where the arm already is still returns."""
    sim, _, robot = cell
    robot.move_l(offset(robot.tcp_pose(), dz=-0.02), speed=0.3)
    assert robot.read_status()["done"]                           # stays high after a motion
    sim.scan_time = 0.1
    T1 = offset(robot.tcp_pose(), 0.05, 0.0, -0.03)
    robot.move_l(T1, speed=0.3, accel=2.0)
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4
    q1 = robot.joints() + np.radians([5, 0, 0, 0, 0, 5])
    robot.move_j(q1, speed=1.0, accel=3.0)
    assert np.max(np.abs(robot.joints() - q1)) < 1e-4
    starts = sim.starts
    robot.move_l(robot.tcp_pose(), speed=0.3)                    # already there
    time.sleep(0.2)
    assert sim.starts == starts + 1 and np.max(np.abs(robot.joints() - q1)) < 1e-4


def test_handshake_timeout_when_plc_never_acknowledges(cell):
    sim, _, robot = cell
    sim.never_ack = True
    t = time.monotonic()
    with pytest.raises(HandshakeTimeout, match="acknowledge"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.05), speed=0.2)
    took = time.monotonic() - t
    assert 1.0 <= took < 2.5                                       # the map's ack_timeout is 1 s
    assert sim.last_command == 0                                   # command returned to idle


def test_error_flag_during_move_reports_code_and_reset(cell):
    sim, _, robot = cell
    check_error_during_move(robot, lambda: sim.inject_error(777), ModbusMotionFailed, 777)
    assert robot.safety() is SafetyState.FAULT
    with pytest.raises(ModbusMotionFailed, match="reset"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.02))
    robot.reset()
    assert robot.safety() is SafetyState.NORMAL
    robot.move_l(offset(robot.tcp_pose(), dz=-0.02), speed=0.3)


def test_estop_and_safeguard(cell):
    sim, _, robot = cell
    check_estop_during_move(robot, lambda: sim.set_estop(True), lambda: sim.set_estop(False), match="emergency stop")
    sim.set_safeguard(True)
    assert robot.safety() is SafetyState.SAFEGUARD_STOP
    with pytest.raises(DeviceFault, match="safeguard"):
        robot.move_l(offset(robot.tcp_pose(), dz=-0.02))


def test_stop_during_move(cell):
    sim, _, robot = cell
    check_stop_from_another_thread(robot, ModbusMotionFailed, still_tol=1e-6)


def test_heartbeat_loss_stops_the_arm(cell):
    sim, _, robot = cell
    e1 = robot.read_status()["heartbeat_echo"]
    time.sleep(0.5)
    assert robot.read_status()["heartbeat_echo"] != e1             # the PLC mirrors a live heartbeat
    robot._hb_stop.set()                                           # cellctl's heartbeat dies
    robot.move_l(offset(robot.tcp_pose(), 0.25, 0, 0), speed=0.1, wait=False)
    with pytest.raises(ModbusMotionFailed) as e:
        robot.wait_motion()
    assert e.value.code == 901
    assert sim.error and not sim.busy                              # the PLC stopped the arm
    assert robot.safety() is SafetyState.FAULT


def test_stale_heartbeat_echo_is_unavailable(cell):
    sim, _, robot = cell
    sim.echo_frozen = True
    robot.read_status()
    time.sleep(1.3)
    with pytest.raises(DeviceUnavailable, match="heartbeat echo"):
        robot.read_status()


def test_lost_connection_is_unavailable(cell):
    sim, srv, robot = cell
    srv.close()
    with pytest.raises(DeviceUnavailable):
        robot.tcp_pose()
    assert robot.status()["connected"] is False


def test_slow_plc_times_out(cell):
    sim, _, robot = cell
    sim.response_delay = 4.0
    t = time.monotonic()
    with pytest.raises(DeviceUnavailable):
        robot.tcp_pose()
    assert time.monotonic() - t < 3.5                              # the 1.5 s timeout, not the 4 s delay


def test_connection_refused():
    r = ModbusRobot("x", ModbusRobotConfig(type="modbus", port=free_port(), register_map=str(EXAMPLE), timeout=0.3))
    with pytest.raises(DeviceUnavailable):
        r.configure()


def test_bad_map_refused_before_connecting(tmp_path):
    data = example_data()
    data["pose"]["actual"][0] = "nowhere"
    r = ModbusRobot("x", ModbusRobotConfig(type="modbus", port=1, register_map=str(write_map(tmp_path, data))))
    with pytest.raises(ConfigError, match="unknown register 'nowhere'"):
        r.configure()


def test_cli_serves_map_and_rejects_bad_map(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "cellctl", "sim", "modbus-robot", "--map", str(EXAMPLE), "--port", "0",
                          "--control-port", "0"], env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        kind, port = p.stdout.readline().split()
        ckind, cport = p.stdout.readline().split()
        assert kind == "PORT" and ckind == "CONTROL" and p.stdout.readline().strip() == "READY"
        r = ModbusRobot("cli", ModbusRobotConfig(type="modbus", port=int(port), register_map=str(EXAMPLE)), workspace=WS)
        r.configure()
        r.activate()
        T1 = offset(r.tcp_pose(), dz=-0.05)
        r.move_l(T1, speed=0.5, accel=2.0)
        assert np.linalg.norm(r.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4
        import socket
        with socket.create_connection(("127.0.0.1", int(cport)), timeout=2) as c:
            f = c.makefile("rw")
            f.write("estop on\n")
            f.flush()
            assert f.readline().strip() == "OK"
            assert r.safety() is SafetyState.ESTOP
            f.write("teleport\n")
            f.flush()
            assert f.readline().startswith("ERR")
        r.shutdown()
    finally:
        p.terminate()
        assert p.wait(5) == 0
    data = example_data()
    data["flags"]["done"]["register"] = "missing"
    bad = subprocess.run([sys.executable, "-m", "cellctl", "sim", "modbus-robot", "--map",
                          str(write_map(tmp_path, data)), "--port", "0"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "unknown register 'missing'" in bad.stderr


def test_random_targets_never_command_outside_workspace(cell):
    """Property: of 10,000 random targets (random pose, some infinite), every motion the PLC started
    lies in the workspace; the refused ones wrote nothing."""
    sim, _, robot = cell

    def spoil(T, i):
        T[1, i % 3] = np.inf

    check_random_targets_stay_in_workspace(robot, ModbusProbe(sim), seed=5, corrupt_every=89, corrupt=spoil,
                                           controller_failure=ModbusMotionFailed)


def test_example_cell_configs_build_through_the_registry():
    from cellctl import drivers
    from cellctl.config import load_config
    from cellctl.drivers.gripper.robotiq_rtu import RobotiqGripper
    from cellctl.drivers.robot.hans import HansRobot
    for name, robot_cls in (("hans_cell.yaml", HansRobot), ("modbus_cell.yaml", ModbusRobot)):
        cfg = load_config(REPO / "config" / "examples" / name)
        kw = {"base_dir": cfg._base_dir} if cfg.robot.type == "modbus" else {}
        robot = drivers.make_robot("robot", cfg.robot, workspace=cfg.workspace, **kw)
        gripper = drivers.make_gripper("gripper", cfg.gripper)
        assert isinstance(robot, robot_cls) and isinstance(gripper, RobotiqGripper)
        assert isinstance(robot, drivers.base.Robot) and isinstance(gripper, drivers.base.Gripper)
        if name == "modbus_cell.yaml":
            assert robot.map_path.resolve() == EXAMPLE.resolve()
            assert load_register_map(robot.map_path).commands.start == 1
