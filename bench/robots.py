"""Robot benchmark: achieved RTDE receive rate and period jitter (p50/p99), and command
round-trip latency for each robot/gripper driver against its simulator.

Runs bench/ur.py (UR10 at 125 Hz and UR10e at 500 Hz against the fake UR controller) and
bench/hans_modbus_robotiq.py (Han's TCP protocol, Modbus register-map arm, Robotiq over a pty
and over socket://), each in its own process since the UR fakes need fixed ports.
Usage: .venv/bin/python bench/robots.py [--only ur|hans]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["ur", "hans"], help="run one part")
    args = ap.parse_args(argv)
    parts = {"ur": "ur.py", "hans": "hans_modbus_robotiq.py"}
    rc = 0
    for key, script in parts.items():
        if args.only and key != args.only:
            continue
        print(f"=== {script}", flush=True)
        rc |= subprocess.call([sys.executable, str(HERE / script)])
    return rc


if __name__ == "__main__":
    sys.exit(main())
