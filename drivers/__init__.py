"""Hardware adapters, chosen by the ``type:`` key of each device section in the config."""
from __future__ import annotations

import importlib

# type name -> "module:Class" (lazy import: an unused driver's SDK is never loaded)
CAMERAS = {
    "blaze_aravis": "cellctl.drivers.camera.blaze_aravis:BlazeCamera",
    "xtion_openni2": "cellctl.drivers.camera.xtion_openni2:XtionCamera",
    "genicam3d_aravis": "cellctl.drivers.camera.structured_light:GenICam3DCamera",
    "gentl": "cellctl.drivers.camera.structured_light:GenTLCamera",
    "replay": "cellctl.drivers.camera.replay:ReplayCamera",
}
ROBOTS = {
    "ur_rtde": "cellctl.drivers.robot.ur_rtde:URRobot",
    "hans": "cellctl.drivers.robot.hans:HansRobot",
    "modbus": "cellctl.drivers.robot.modbus:ModbusRobot",
}
GRIPPERS = {
    "ur_tool_io": "cellctl.drivers.gripper.ur_tool_io:URToolIOGripper",
    "robotiq_rtu": "cellctl.drivers.gripper.robotiq_rtu:RobotiqGripper",
}


def _load(table: dict, kind: str, type_name: str):
    try:
        target = table[type_name]
    except KeyError:
        raise ValueError(f"unknown {kind} type {type_name!r}; known: {', '.join(sorted(table))}") from None
    mod, cls = target.split(":")
    return getattr(importlib.import_module(mod), cls)


def make_camera(name: str, cfg, **kw):
    return _load(CAMERAS, "camera", cfg.type)(name, cfg, **kw)


def make_robot(name: str, cfg, **kw):
    return _load(ROBOTS, "robot", cfg.type)(name, cfg, **kw)


def make_gripper(name: str, cfg, **kw):
    return _load(GRIPPERS, "gripper", cfg.type)(name, cfg, **kw)
