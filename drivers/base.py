"""Driver interfaces: lifecycle (after ros2_control), Camera, Robot, Gripper, and their errors."""
from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from cellctl.errors import DeviceError, DeviceFault, DeviceUnavailable, MotionRefused  # noqa: F401
from cellctl.frame import Frame


class SafetyState(str, enum.Enum):
    NORMAL = "NORMAL"
    REDUCED = "REDUCED"
    PROTECTIVE_STOP = "PROTECTIVE_STOP"
    SAFEGUARD_STOP = "SAFEGUARD_STOP"
    ESTOP = "ESTOP"
    FAULT = "FAULT"

    @property
    def motion_allowed(self) -> bool:
        return self in (SafetyState.NORMAL, SafetyState.REDUCED)


@dataclass(frozen=True)
class GripResult:
    holding: bool
    detail: str = ""


@runtime_checkable
class Lifecycle(Protocol):
    name: str

    def configure(self) -> None:
        """Connect and check identity. Raises DeviceUnavailable / DeviceFault."""

    def activate(self) -> None:
        """Start streaming / enable motion."""

    def deactivate(self) -> None: ...

    def cleanup(self) -> None: ...

    def shutdown(self) -> None:
        """Release everything; runs once, never raises."""

    def status(self) -> dict:
        """Plain-value status for the bus."""


@runtime_checkable
class Camera(Lifecycle, Protocol):
    def capture(self, *, timeout: float = 5.0) -> Frame: ...


@runtime_checkable
class Robot(Lifecycle, Protocol):
    def tcp_pose(self) -> np.ndarray:
        """T_base_tool, 4x4, metres."""

    def joints(self) -> np.ndarray:
        """Joint positions, radians."""

    def move_j(self, q, *, speed: float = 1.0, accel: float = 1.4, wait: bool = True) -> None:
        """Joint move; speed rad/s, accel rad/s^2."""

    def move_l(self, T_base_tool: np.ndarray, *, speed: float = 0.25, accel: float = 1.2,
               wait: bool = True) -> None:
        """Linear tool move to T_base_tool; speed m/s, accel m/s^2."""

    def stop(self) -> None:
        """Stop motion; safe from any thread, never blocks."""

    def safety(self) -> SafetyState: ...

    def is_moving(self) -> bool: ...


@runtime_checkable
class Gripper(Lifecycle, Protocol):
    def open(self) -> None: ...

    def grip(self, *, force: float | None = None) -> GripResult: ...

    def holding(self) -> bool: ...


class ShutdownViaCleanup:
    """Lifecycle mixin for drivers whose shutdown is their cleanup(): runs it, never raises,
    and leaves ``_state`` at "shutdown"."""

    def shutdown(self) -> None:
        try:
            self.cleanup()
        except Exception:  # shutdown never raises
            pass
        self._state = "shutdown"


class ShutdownStopsMotion:
    """Lifecycle mixin for arm drivers: shutdown stops any motion while connected, then closes the
    connections; runs once, never raises. The driver provides ``name``, ``_connected()``,
    ``stop()`` and ``_drop()``, and sets ``_shut = False`` when built."""

    def shutdown(self) -> None:
        if self._shut:
            return
        self._shut = True
        try:
            if self._connected():
                self.stop()
        except Exception:  # noqa: BLE001 - shutdown never raises
            logging.getLogger(type(self).__module__).exception("%s: stop during shutdown failed", self.name)
        self._drop()
