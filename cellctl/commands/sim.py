"""cellctl sim [DEVICE ...]: the whole simulated cell, or one simulated device in the foreground."""
from __future__ import annotations

import importlib

# device -> module with main(argv) -> int
DEVICES = {
    "ur": "cellctl.drivers.sim.ur_controller",
    "camera": "cellctl.drivers.sim.tof_camera",
    "hans": "cellctl.drivers.sim.hans_controller",
    "modbus-robot": "cellctl.drivers.sim.modbus_robot",
    "robotiq": "cellctl.drivers.sim.robotiq",
    "sl-camera": "cellctl.drivers.sim.sl_camera",
}


def add_arguments(p):
    p.add_argument("device", nargs="?", choices=sorted(DEVICES), help="one device; the whole cell if omitted")
    p.add_argument("rest", nargs="...", help="the device's own options (see cellctl sim DEVICE --help)")
    p.add_argument("--config", help="cell config (embedded sim.yaml by default), whole-cell mode only")


def run(args) -> int:
    if args.device:
        return int(importlib.import_module(DEVICES[args.device]).main(args.rest) or 0)
    from cellctl.simcell import run_cell_foreground
    return run_cell_foreground(args.config)
