"""Asus Xtion (and other PrimeSense-type RGB-D cameras) over OpenNI2: depth + color, registration, intrinsics."""
from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from cellctl.drivers.camera._common import CameraLifecycle
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Frame, Intrinsics, depth_to_points

log = logging.getLogger(__name__)

CLOSE_SETTLE_S = 0.1
_init_lock = threading.Lock()
_initialized_from: str | None = None


def _openni2(library_path: str):
    """The openni2 module, initialized once per process (OpenNI2 is process-global)."""
    global _initialized_from
    try:
        from openni import openni2
    except ImportError as e:
        raise DeviceFault(f"the openni package is not installed: {e}") from None
    with _init_lock:
        if not openni2.is_initialized():
            try:
                openni2.initialize(library_path)
            except Exception as e:
                raise DeviceFault(f"cannot load OpenNI2 from {library_path}: {e}") from None
            _initialized_from = library_path
    return openni2


def intrinsics_from_fov(width: int, height: int, hfov_rad: float, vfov_rad: float) -> Intrinsics:
    """Pinhole intrinsics of a width x height image with the given fields of view (radians)."""
    fx = width / (2.0 * math.tan(hfov_rad / 2.0))
    fy = height / (2.0 * math.tan(vfov_rad / 2.0))
    return Intrinsics(width, height, fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)


class XtionCamera(CameraLifecycle):
    """An OpenNI2 RGB-D camera (Asus Xtion, PrimeSense Carmine; OpenNI2's Dummy device for tests).

    ``cfg``: cellctl.config.XtionConfig. ``configure()`` opens ``uri`` (the first device when
    unset), sets video modes, mirroring (off by default) and depth-to-color registration when
    the device supports it (status ``registration``: "depth_to_color" / "unsupported" / "off").
    Intrinsics: config > the stream's field of view > ``fov_deg``; with registration on, those of
    the color camera. ``capture(timeout)``: depth (float32 metres, 0 invalid), points, color
    (H x W x 3 uint8 RGB) when enabled."""

    def __init__(self, name: str, cfg):
        self.name, self.cfg = name, cfg
        self._dev = self._depth = self._color = None
        self._lock = threading.Lock()
        self._state = "unconfigured"
        self._intr: Intrinsics | None = None
        self._intr_source = "none"
        self._registration = "off"
        self._mirror = "unknown"
        self._depth_unit_m = 0.001
        self._stopped_at = -1e9
        self._info: dict = {}
        self._frames = 0
        self._timeouts = 0
        self._last_invalid = None
        self._flagged = 0

    def _uri(self) -> str:
        return self.cfg.uri if self.cfg.uri else "(first device)"

    # ------------------------------------------------------------ lifecycle
    def _configure(self) -> None:
        c = self.cfg
        openni2 = _openni2(c.library_path)
        self._close()
        try:
            self._dev = openni2.Device(c.uri.encode()) if c.uri else openni2.Device.open_any()
        except Exception as e:
            raise DeviceUnavailable(f"{self.name}: cannot open OpenNI2 device {self._uri()}: {e}") from None
        info = self._dev.get_device_info()
        self._info = {"uri": info.uri.decode(errors="replace"), "vendor": info.vendor.decode(errors="replace"),
                      "model": info.name.decode(errors="replace")}
        if not self._dev.has_sensor(openni2.SENSOR_DEPTH):
            raise DeviceFault(f"{self.name}: device {self._uri()} has no depth sensor")
        self._depth = self._dev.create_depth_stream()
        self._set_mode(self._depth, c.depth_mode, "depth", openni2)
        pf = self._depth.get_video_mode().pixelFormat
        if pf == openni2.PIXEL_FORMAT_DEPTH_100_UM:
            self._depth_unit_m = 1e-4
        elif pf == openni2.PIXEL_FORMAT_DEPTH_1_MM:
            self._depth_unit_m = 1e-3
        else:
            raise DeviceFault(f"{self.name}: depth pixel format {pf} is not supported (1 mm or 100 um)")
        self._mirror = self._set_mirroring(self._depth)
        want_color = c.color and self._dev.has_sensor(openni2.SENSOR_COLOR)
        if c.color and not want_color:
            log.warning("%s: device %s has no color sensor", self.name, self._uri())
        if want_color:
            self._color = self._dev.create_color_stream()
            self._set_mode(self._color, c.color_mode, "color", openni2)
            cpf = self._color.get_video_mode().pixelFormat
            if cpf != openni2.PIXEL_FORMAT_RGB888:
                raise DeviceFault(f"{self.name}: color pixel format {cpf} is not supported (RGB888)")
            self._set_mirroring(self._color)
            try:
                self._dev.set_depth_color_sync_enabled(True)
            except Exception as e:
                log.info("%s: depth/color sync not available: %s", self.name, e)
        self._registration = "off"
        if want_color and c.register_depth_to_color:
            mode = openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
            if self._dev.is_image_registration_mode_supported(mode):
                try:
                    self._dev.set_image_registration_mode(mode)
                    self._registration = "depth_to_color"
                except Exception as e:
                    log.warning("%s: registration refused: %s", self.name, e)
                    self._registration = "unsupported"
            else:
                log.warning("%s: device %s cannot register depth to color", self.name, self._uri())
                self._registration = "unsupported"
        self._intr, self._intr_source = self._intrinsics()

    def _set_mode(self, stream, mode, what, openni2) -> None:
        if mode is None:
            return
        w, h, fps = mode
        cur = stream.get_video_mode()
        if (cur.resolutionX, cur.resolutionY, cur.fps) == (w, h, fps):
            return
        modes = stream.get_sensor_info().videoModes
        for m in modes:
            if (m.resolutionX, m.resolutionY, m.fps) == (w, h, fps):
                try:
                    stream.set_video_mode(m)
                except Exception as e:
                    raise DeviceFault(f"{self.name}: cannot set {what} mode {w}x{h}@{fps}: {e}") from None
                return
        have = ", ".join(f"{m.resolutionX}x{m.resolutionY}@{m.fps}" for m in modes)
        raise DeviceFault(f"{self.name}: {what} mode {w}x{h}@{fps} not offered (modes: {have})")

    def _set_mirroring(self, stream) -> str:
        try:
            stream.set_mirroring_enabled(bool(self.cfg.mirror))
            return "on" if self.cfg.mirror else "off"
        except Exception:
            # OpenNI2 streams are unmirrored unless asked; a device without the property stays as it is
            if self.cfg.mirror:
                raise DeviceFault(f"{self.name}: mirroring requested but the device cannot mirror") from None
            return "not settable"

    def _intrinsics(self) -> tuple[Intrinsics, str]:
        c = self.cfg
        ref = self._color if self._registration == "depth_to_color" else self._depth
        m = self._depth.get_video_mode()
        if self._registration == "depth_to_color":
            cm = self._color.get_video_mode()
            if (cm.resolutionX, cm.resolutionY) != (m.resolutionX, m.resolutionY):
                log.warning("%s: registered depth %dx%d and color %dx%d differ in size", self.name,
                            m.resolutionX, m.resolutionY, cm.resolutionX, cm.resolutionY)
        w, h = m.resolutionX, m.resolutionY
        if c.intrinsics is not None:
            intr = Intrinsics.from_json(c.intrinsics)
            if (intr.width, intr.height) != (w, h):
                raise DeviceFault(f"{self.name}: intrinsics are {intr.width}x{intr.height}, depth is {w}x{h}")
            return intr, "config"
        try:
            hfov, vfov = ref.get_horizontal_fov(), ref.get_vertical_fov()
            if hfov > 0 and vfov > 0:
                return intrinsics_from_fov(w, h, hfov, vfov), "device field of view"
        except Exception:
            pass
        return intrinsics_from_fov(w, h, math.radians(c.fov_deg[0]), math.radians(c.fov_deg[1])), "config fov_deg"

    def activate(self) -> None:
        with self._lock:
            if self._depth is None:
                raise DeviceFault(f"{self.name}: activate before configure")
            try:
                self._depth.start()
                if self._color is not None:
                    self._color.start()
            except Exception as e:
                raise DeviceUnavailable(f"{self.name}: cannot start streams of {self._uri()}: {e}") from None
            self._state = "active"

    def deactivate(self) -> None:
        with self._lock:
            if self._state == "active":
                for s in (self._depth, self._color):
                    if s is not None:
                        try:
                            s.stop()
                        except Exception as e:
                            log.warning("%s: stop stream: %s", self.name, e)
                self._stopped_at = time.monotonic()
                self._state = "configured"

    def _close(self) -> None:
        # OpenNI2 drivers keep producing frames for a moment after stop(); destroying a stream or the
        # device in that window crashed the process (seen with the Dummy device), so let them settle
        wait = CLOSE_SETTLE_S - (time.monotonic() - self._stopped_at)
        if self._depth is not None and wait > 0:
            time.sleep(wait)
        for s in (self._depth, self._color):
            if s is not None:
                try:
                    s.close()
                except Exception:
                    pass
        if self._dev is not None:
            time.sleep(CLOSE_SETTLE_S)
            try:
                self._dev.close()
            except Exception:
                pass
        self._dev = self._depth = self._color = None

    def status(self) -> dict:
        return {"name": self.name, "type": "xtion_openni2", "state": self._state, **self._info,
                "registration": self._registration, "mirroring": self._mirror, "color": self._color is not None,
                "intrinsics_source": self._intr_source, "frames": self._frames, "timeouts": self._timeouts,
                "last_invalid_fraction": self._last_invalid, "frames_flagged_invalid": self._flagged}

    # ------------------------------------------------------------ frames
    def _read(self, stream, timeout: float, what: str):
        from openni import openni2
        if openni2.wait_for_any_stream([stream], timeout) is None:
            self._timeouts += 1
            raise DeviceUnavailable(f"{self.name}: no {what} frame from {self._uri()} within {timeout:.3g} s")
        return stream.read_frame()

    def capture(self, *, timeout: float = 5.0) -> Frame:
        """Next depth frame (and the matching color frame), seconds. DeviceUnavailable on timeout."""
        with self._lock:
            self._require_active()
            deadline = time.monotonic() + timeout
            df = self._read(self._depth, timeout, "depth")
            raw = np.frombuffer(df.get_buffer_as_uint16(), dtype=np.uint16).reshape(df.height, df.width)
            depth = (raw.astype(np.float32) * np.float32(self._depth_unit_m)).astype(np.float32)
            color = None
            if self._color is not None:
                cf = self._read(self._color, max(deadline - time.monotonic(), 0.05), "color")
                color = np.frombuffer(cf.get_buffer_as_uint8(), dtype=np.uint8).reshape(cf.height, cf.width, 3).copy()
            intr = self._intr
            points = depth_to_points(depth, intr)
            invalid = float(np.count_nonzero(raw == 0)) / raw.size
            too_many = invalid > self.cfg.max_invalid_fraction
            self._count_frame(invalid, too_many)
            meta = {"invalid_fraction": invalid, "too_many_invalid": too_many, "frame_index": int(df.frameIndex),
                    "device_timestamp_us": int(df.timestamp), "registered": self._registration == "depth_to_color",
                    "intrinsics_source": self._intr_source}
            return Frame(points=points, stamp=time.time(), camera_id=self.name, intrinsics=intr, depth=depth,
                         color=color, meta=meta)
