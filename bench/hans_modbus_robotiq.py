"""Command round-trip latency of the Han's, Modbus robot and Robotiq drivers against their simulators.

For each driver: p50 / p99 of one state read through the driver, next to a raw protocol request
of the same kind sent in the same process (the baseline), and their ratio. Also the time of a
short linear move against its trapezoid estimate. Run: .venv/bin/python bench/hans_modbus_robotiq.py
"""
from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np

from cellctl.config import HansConfig, ModbusRobotConfig, RobotiqConfig, WorkspaceConfig
from cellctl.drivers.gripper.robotiq_rtu import RobotiqGripper
from cellctl.drivers.robot.hans import HansRobot
from cellctl.drivers.robot.modbus import ModbusRobot, load_register_map
from cellctl.drivers.sim.hans_controller import HansControllerSim, HansServer
from cellctl.drivers.sim.modbus_robot import ModbusRobotServer, ModbusRobotSim
from cellctl.drivers.sim.robotiq import PtyServer, RobotiqSim, TcpServer

N = 300
MAP = Path(__file__).resolve().parents[1] / "config" / "examples" / "hans_plc_map.yaml"


def timed(fn, n=N) -> np.ndarray:
    fn()
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out * 1000.0


def row(name: str, drv: np.ndarray, base: np.ndarray):
    p50, p99, b50 = np.percentile(drv, 50), np.percentile(drv, 99), np.percentile(base, 50)
    print(f"{name:34s} p50 {p50:7.3f} ms  p99 {p99:7.3f} ms   baseline p50 {b50:7.3f} ms   ratio {p50 / b50:5.2f}")


def move_time(robot, dx: float, v: float, a: float) -> tuple[float, float]:
    T1 = robot.tcp_pose()
    T1[0, 3] += dx
    t = time.perf_counter()
    robot.move_l(T1, speed=v, accel=a)
    return time.perf_counter() - t, dx / v + v / a


def bench_hans():
    srv = HansServer(HansControllerSim()).start()
    r = HansRobot("hans", HansConfig(type="hans", port=srv.port, poll_period=0.01), WorkspaceConfig())
    r.configure()
    r.activate()
    raw_sock = socket.create_connection(("127.0.0.1", srv.port))
    raw_sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def raw(cmd: bytes):
        def call():
            raw_sock.sendall(cmd)
            buf = b""
            while b";" not in buf:
                buf += raw_sock.recv(1024)
        return call

    row("hans: read_fsm (ReadCurFSM)", timed(r.read_fsm), timed(raw(b"ReadCurFSM,0,;")))
    row("hans: tcp_pose (ReadActPos)", timed(r.tcp_pose), timed(raw(b"ReadActPos,0,;")))
    row("hans: safety (2 requests)", timed(r.safety), timed(raw(b"ReadRobotState,0,;")))
    took, est = move_time(r, 0.1, 0.25, 1.0)
    print(f"{'hans: move_l 100 mm @ 0.25 m/s':34s} {took:.3f} s (trapezoid {est:.3f} s, ratio {took / est:.2f})")
    raw_sock.close()
    r.shutdown()
    srv.close()


def bench_modbus():
    from pymodbus.client import ModbusTcpClient
    sim = ModbusRobotSim(load_register_map(MAP))
    srv = ModbusRobotServer(sim).start()
    r = ModbusRobot("plc", ModbusRobotConfig(type="modbus", port=srv.port, register_map=str(MAP), poll_period=0.01),
                    WorkspaceConfig())
    r.configure()
    r.activate()
    raw = ModbusTcpClient("127.0.0.1", port=srv.port)
    raw.connect()
    row("modbus: read_status (2 FC03 reads)", timed(r.read_status),
        timed(lambda: raw.read_holding_registers(0, count=3, device_id=1)))
    took, est = move_time(r, 0.1, 0.25, 1.0)
    print(f"{'modbus: move_l 100 mm @ 0.25 m/s':34s} {took:.3f} s (trapezoid {est:.3f} s, ratio {took / est:.2f})")
    raw.close()
    r.shutdown()
    srv.close()


def bench_robotiq():
    sim = RobotiqSim(activation_time=0.1)
    for label, srv in (("pty", PtyServer(sim).start()), ("socket://", TcpServer(sim).start())):
        port = srv.path if label == "pty" else f"socket://127.0.0.1:{srv.port}"
        g = RobotiqGripper("g", RobotiqConfig(type="robotiq_rtu", port=port))
        g.configure()
        g.activate()
        raw = g._client                      # the same line, without the driver's decoding and checks
        row(f"robotiq {label}: read_status", timed(g.read_status, 200),
            timed(lambda: raw.read_holding_registers(0x07D0, count=3, device_id=9), 200))
        sim.object_width_mm = 40.0
        t = time.perf_counter()
        res = g.grip()
        took = time.perf_counter() - t
        print(f"{'robotiq ' + label + ': grip 85 -> 40 mm':34s} {took:.3f} s (150 mm/s: {45 / 150:.3f} s), "
              f"holding={res.holding}")
        g.open()
        g.shutdown()
        srv.close()


if __name__ == "__main__":
    bench_hans()
    bench_modbus()
    bench_robotiq()
