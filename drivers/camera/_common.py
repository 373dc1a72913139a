"""Lifecycle and frame bookkeeping shared by the camera drivers (GenICam 3D, GenTL, OpenNI2)."""
from __future__ import annotations

from cellctl.drivers.base import ShutdownViaCleanup
from cellctl.errors import DeviceFault


class CameraLifecycle(ShutdownViaCleanup):
    """configure / cleanup / shutdown for a camera driver that provides ``name``, ``_lock``,
    ``_state``, ``_configure()`` (open and set up the device, called under the lock), ``_close()``
    (release everything, never raises), ``deactivate()`` and the frame counters ``_frames``,
    ``_last_invalid`` and ``_flagged``."""

    def configure(self) -> None:
        """Open and set up the device; on any error release it again (another client may take
        the camera) and stay unconfigured."""
        with self._lock:
            try:
                self._configure()
            except Exception:
                self._close()
                self._state = "unconfigured"
                raise
            self._state = "configured"

    def cleanup(self) -> None:
        """Stop streaming and release the device."""
        self.deactivate()
        with self._lock:
            self._close()
            self._state = "unconfigured"

    def _require_active(self) -> None:
        if self._state != "active":
            raise DeviceFault(f"{self.name}: capture while not active")

    def _count_frame(self, invalid_fraction: float, too_many_invalid: bool) -> None:
        """Book one delivered frame: its invalid pixel fraction (0..1) and whether it was flagged."""
        self._frames += 1
        self._last_invalid = invalid_fraction
        self._flagged += int(too_many_invalid)
