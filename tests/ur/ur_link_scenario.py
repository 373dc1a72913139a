"""Child process for the link tests: drop ("drop") or stall ("stall") the fake's links, report JSON."""
import json
import os
import sys
import time

import numpy as np

from cellctl.drivers.robot.ur_rtde import URRobot
from cellctl.drivers.sim.ur_controller import inject

sys.path.insert(0, os.path.dirname(__file__))
from ur_fake import WORKSPACE, ur_config  # noqa: E402


def wait_for(pred, timeout):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and not pred():
        time.sleep(0.05)


def main(host, control_port, mode):
    res = {}
    robot = URRobot("arm", ur_config(host, connect_timeout=1.0), WORKSPACE)
    robot.configure()
    robot.activate()
    T = robot.tcp_pose()
    if mode == "drop":
        inject(host, control_port, "drop_connections")
        time.sleep(0.5)
        wait_for(lambda: robot.status()["connected"], 10)
        res["after_drop"] = {k: robot.status()[k] for k in ("connected", "reconnects")}
        T[2, 3] -= 0.05
        robot.move_l(T, speed=0.25, accel=1.0)
        res["move_after_drop_err_mm"] = float(np.linalg.norm(robot.tcp_pose()[:3, 3] - T[:3, 3]) * 1000)
        robot.shutdown()
        print(json.dumps(res), flush=True)
        return
    inject(host, control_port, "hang", on=True)
    wait_for(lambda: not robot.status()["connected"], 5)
    res["during_stall"] = {"connected": robot.status()["connected"]}
    try:
        robot.move_l(robot.tcp_pose() if robot.status()["connected"] else T)
        res["move_during_stall"] = "sent"
    except Exception as e:  # reported by type
        res["move_during_stall"] = type(e).__name__
    inject(host, control_port, "hang", on=False)
    wait_for(lambda: robot.status()["connected"], 10)
    res["after_stall"] = {"connected": robot.status()["connected"]}
    T[2, 3] -= 0.05
    robot.move_l(T, speed=0.25, accel=1.0)
    res["move_after_stall_err_mm"] = float(np.linalg.norm(robot.tcp_pose()[:3, 3] - T[:3, 3]) * 1000)
    robot.shutdown()
    print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
