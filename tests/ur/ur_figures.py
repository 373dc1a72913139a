"""Figures for docs/ur.md (not a test): the driver against a fake UR10 on 127.0.0.21.

Run: .venv/bin/python tests/ur/ur_figures.py   (prints one JSON object)
"""
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from ur_fake import WORKSPACE, start_fake, stop_fake, ur_config  # noqa: E402

from cellctl.drivers.robot.ur_rtde import URRobot  # noqa: E402


def main() -> None:
    fake = start_fake("127.0.0.21", "ur10", ["--no-world"])
    robot = URRobot("arm", ur_config(fake.host), WORKSPACE)
    out = {}
    try:
        t = time.monotonic()
        robot.configure()
        robot.activate()
        out["configure_activate_s"] = round(time.monotonic() - t, 3)
        T0 = robot.tcp_pose()
        ratios, stops, pstops, rtts = [], [], [], []
        for _ in range(5):
            T1 = T0.copy()
            T1[2, 3] -= 0.3
            t = time.monotonic()
            robot.move_l(T1, speed=0.5, accel=1.0)
            ratios.append((time.monotonic() - t) / (0.3 / 0.5 + 0.5 / 1.0))
            robot.move_l(T0, speed=1.0, accel=2.0)
            # stop latency of a slow asynchronous move
            robot.move_l(T1, speed=0.1, accel=1.0, wait=False)
            time.sleep(0.4)
            t = time.monotonic()
            robot.stop()
            try:
                robot.wait(5)
            except Exception:
                pass
            stops.append(time.monotonic() - t)
            robot.move_l(T0, speed=1.0, accel=2.0)
            # protective stop -> DeviceFault of a running blocking move
            err = {}

            def mover():
                try:
                    robot.move_l(T1, speed=0.1, accel=1.0)
                except Exception:  # the time is what counts here
                    err["t"] = time.monotonic()
            th = threading.Thread(target=mover)
            th.start()
            time.sleep(0.4)
            t = time.monotonic()
            fake.inject("protective_stop")
            th.join()
            pstops.append(err["t"] - t)
            fake.inject("clear_protective_stop")
            time.sleep(0.1)
            robot.move_l(T0, speed=1.0, accel=2.0)
            # command round trip through the control worker (a tool output switch)
            t = time.monotonic()
            robot.set_tool_digital_out(0, True)
            rtts.append(time.monotonic() - t)
            robot.set_tool_digital_out(0, False)
        out["moveL_time_vs_profile_median"] = round(statistics.median(ratios), 3)
        out["stop_to_halt_s_median"] = round(statistics.median(stops), 3)
        out["protective_stop_to_fault_s_median"] = round(statistics.median(pstops), 4)
        out["protective_stop_to_fault_s_max"] = round(max(pstops), 4)
        out["tool_output_round_trip_ms_median"] = round(1000 * statistics.median(rtts), 1)
        out["final_pose_error_mm"] = round(float(np.linalg.norm(robot.tcp_pose()[:3, 3] - T0[:3, 3]) * 1000), 3)
    finally:
        robot.shutdown()
        stop_fake(fake)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
