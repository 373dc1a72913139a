"""Vacuum gripper on a UR arm's tool digital I/O: one output switches the vacuum, an optional input
reports vacuum ok (part held)."""
from __future__ import annotations

import time

from cellctl.config import URToolIOConfig
from cellctl.drivers.base import GripResult
from cellctl.errors import DeviceUnavailable


class URToolIOGripper:
    """Suction gripper driven through ``robot.set_tool_digital_out`` (robot: an active URRobot).

    Without a vacuum-sensor input, ``grip()`` cannot observe the part and reports holding=True with
    detail "no vacuum sensor"; with one, holding is the sensor's state after ``settle_time`` s."""

    def __init__(self, name: str, cfg: URToolIOConfig, robot):
        self.name, self.cfg, self.robot = name, cfg, robot
        self._last = "unknown"

    def configure(self) -> None:
        for method in ("set_tool_digital_out", "tool_digital_in", "tool_digital_out"):
            if not hasattr(self.robot, method):
                raise DeviceUnavailable(f"{self.name}: robot {getattr(self.robot, 'name', self.robot)!r} has no tool I/O")

    def activate(self) -> None:
        """Nothing to start: the robot's control connection carries the tool I/O."""

    def deactivate(self) -> None: ...

    def cleanup(self) -> None: ...

    def shutdown(self) -> None:
        """Leaves the vacuum as it is (releasing would drop a carried part). Never raises."""

    def status(self) -> dict:
        st = {"name": self.name, "type": "ur_tool_io", "output": self.cfg.output,
              "vacuum_sensor_input": self.cfg.vacuum_sensor_input, "last": self._last}
        try:
            st["vacuum_on"] = self.robot.tool_digital_out(self.cfg.output)
            st["holding"] = self.holding()
        except Exception as e:  # status must always answer
            st["error"] = str(e)
        return st

    def open(self) -> None:
        """Vacuum off (release), then wait settle_time s."""
        self.robot.set_tool_digital_out(self.cfg.output, False)
        self._last = "open"
        time.sleep(self.cfg.settle_time)

    def grip(self, *, force: float | None = None) -> GripResult:
        """Vacuum on; with a sensor, wait up to settle_time s for vacuum ok. ``force`` is ignored."""
        self.robot.set_tool_digital_out(self.cfg.output, True)
        self._last = "grip"
        n = self.cfg.vacuum_sensor_input
        if n is None:
            time.sleep(self.cfg.settle_time)
            return GripResult(True, "no vacuum sensor: grip not verified")
        t_end = time.monotonic() + self.cfg.settle_time
        while True:
            if self.robot.tool_digital_in(n):
                return GripResult(True, "vacuum ok")
            if time.monotonic() >= t_end:
                return GripResult(False, f"no vacuum on tool input {n} after {self.cfg.settle_time:.2f} s")
            time.sleep(0.01)

    def holding(self) -> bool:
        """Sensor state when configured, else whether the vacuum output is on."""
        n = self.cfg.vacuum_sensor_input
        return self.robot.tool_digital_in(n) if n is not None else self.robot.tool_digital_out(self.cfg.output)
