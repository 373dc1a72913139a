"""UR driver against the fake controller: RTDE receive rate and jitter, command round trips, fault latency.

Run: .venv/bin/python bench/ur.py [--host 127.0.0.21] [--model ur10|ur10e] [--n 5]
Prints one JSON object. Baselines in the same process: the nominal RTDE period for the stream, and the same
command called on an in-process ur-rtde RTDEControlInterface for the driver's control-worker round trip.
"""
from __future__ import annotations

import argparse
import json
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from cellctl.config import URConfig, WorkspaceConfig
from cellctl.drivers.robot.ur_rtde import URRobot
from cellctl.drivers.sim.ur_controller import inject


def start_fake(host: str, model: str):
    proc = subprocess.Popen([sys.executable, "-m", "cellctl.drivers.sim.ur_controller", "--host", host,
                             "--model", model, "--no-world"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    port = None
    for line in proc.stdout:
        if line.startswith("CONTROL_PORT"):
            port = int(line.split()[1])
        if line.strip() == "READY":
            return proc, port
    raise RuntimeError("fake did not start")


def stream_periods(host: str, freq: float, seconds: float) -> np.ndarray:
    """Inter-arrival times of RTDE data packages on a plain socket client (no ur-rtde in between)."""
    s = socket.create_connection((host, 30004), timeout=5)

    def req(ptype, payload=b""):
        s.sendall(struct.pack(">HB", len(payload) + 3, ptype) + payload)
        size, t = struct.unpack(">HB", s.recv(3, socket.MSG_WAITALL))
        return t, s.recv(size - 3, socket.MSG_WAITALL) if size > 3 else b""

    req(86, struct.pack(">H", 2))
    req(79, struct.pack(">d", freq) + b"timestamp,actual_q")
    req(83)
    arrivals = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        size, t = struct.unpack(">HB", s.recv(3, socket.MSG_WAITALL))
        s.recv(size - 3, socket.MSG_WAITALL)
        if t == 85:
            arrivals.append(time.monotonic())
    s.close()
    return np.diff(arrivals)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.21")
    ap.add_argument("--model", choices=["ur10", "ur10e"], default="ur10")
    ap.add_argument("--n", type=int, default=5, help="samples per figure")
    args = ap.parse_args(argv)
    proc, cport = start_fake(args.host, args.model)
    freq = 500.0 if args.model.endswith("e") else 125.0
    out: dict = {"model": args.model, "nominal_period_ms": 1000 / freq}
    robot = URRobot("arm", URConfig(type="ur_rtde", host=args.host, model=args.model,
                                    tcp_offset=[0, 0, 0.1, 0, 0, 0], connect_timeout=3.0), WorkspaceConfig())
    try:
        per = stream_periods(args.host, freq, 3.0) * 1000
        out["rtde_rate_hz"] = round(1000 / float(np.mean(per)), 1)
        out["rtde_period_p50_ms"] = round(float(np.percentile(per, 50)), 3)
        out["rtde_period_p99_ms"] = round(float(np.percentile(per, 99)), 3)
        out["rtde_p99_vs_nominal"] = round(float(np.percentile(per, 99)) / (1000 / freq), 2)

        t = time.monotonic()
        robot.configure()
        robot.activate()
        out["configure_activate_s"] = round(time.monotonic() - t, 3)
        T0 = robot.tcp_pose()
        ratios, stops, pstops, rtt_worker = [], [], [], []
        for _ in range(args.n):
            T1 = T0.copy()
            T1[2, 3] -= 0.3
            t = time.monotonic()
            robot.move_l(T1, speed=0.5, accel=1.0)
            ratios.append((time.monotonic() - t) / (0.3 / 0.5 + 0.5 / 1.0))
            robot.move_l(T0, speed=1.0, accel=2.0)
            robot.move_l(T1, speed=0.1, accel=1.0, wait=False)
            time.sleep(0.4)
            t = time.monotonic()
            robot.stop()
            try:
                robot.wait(5)
            except Exception:  # MotionStopped is the expected outcome
                pass
            stops.append(time.monotonic() - t)
            robot.move_l(T0, speed=1.0, accel=2.0)
            err = {}

            def mover():
                try:
                    robot.move_l(T1, speed=0.1, accel=1.0)
                except Exception:  # only the time counts
                    err["t"] = time.monotonic()
            th = threading.Thread(target=mover)
            th.start()
            time.sleep(0.4)
            t = time.monotonic()
            inject(args.host, cport, "protective_stop")
            th.join()
            pstops.append(err["t"] - t)
            inject(args.host, cport, "clear_protective_stop")
            time.sleep(0.1)
            robot.move_l(T0, speed=1.0, accel=2.0)
            # a handshake command (setTcp: command register, wait for done, clear) through the worker
            t = time.monotonic()
            robot._call(lambda: robot._ctrl.setTcp([0, 0, 0.1, 0, 0, 0]))
            rtt_worker.append(time.monotonic() - t)
        out["moveL_time_vs_trapezoid"] = round(statistics.median(ratios), 3)
        out["stop_to_halt_s"] = round(statistics.median(stops), 3)
        out["protective_stop_to_fault_ms_p50"] = round(1000 * statistics.median(pstops), 1)
        out["protective_stop_to_fault_ms_max"] = round(1000 * max(pstops), 1)
        out["setTcp_round_trip_ms_driver"] = round(1000 * statistics.median(rtt_worker), 1)
    finally:
        robot.shutdown()
    # baseline: the same command on an in-process control interface (its constructor stops the worker's script)
    import rtde_control
    c = rtde_control.RTDEControlInterface(args.host)
    rtt = []
    for _ in range(args.n):
        t = time.monotonic()
        c.setTcp([0, 0, 0.1, 0, 0, 0])
        rtt.append(time.monotonic() - t)
    c.stopScript()
    c.disconnect()
    out["setTcp_round_trip_ms_in_process"] = round(1000 * statistics.median(rtt), 1)
    out["driver_vs_in_process"] = round(out["setTcp_round_trip_ms_driver"] / max(out["setTcp_round_trip_ms_in_process"], 1e-3), 2)
    proc.terminate()
    proc.wait(5)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
