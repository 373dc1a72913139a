"""Structured-light / generic 3D cameras: GenICam 3D over Aravis (GigE Vision) and any GenTL producer
through harvesters. Both turn Coord3D buffers (point clouds or depth maps, SFNC Scan3d scaling)
plus 2D parts (intensity, color, confidence) into a Frame.

Conversion (shared): raw coordinate q -> (q * Scan3dCoordinateScale + Scan3dCoordinateOffset) in
Scan3dDistanceUnit -> metres. A pixel is invalid when its C (z) value equals Scan3dInvalidDataValue
(when Scan3dInvalidDataFlag is set), is not finite, or z <= 0. ABC formats give organized points
(depth = z); C formats give depth, and points through the pinhole intrinsics.
"""
from __future__ import annotations

import functools
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from cellctl.drivers.camera import aravis_common as ac
from cellctl.drivers.camera._common import CameraLifecycle
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Frame, Intrinsics
from cellctl.frameio import fit_pinhole

log = logging.getLogger(__name__)

# PFNC name -> (dtype, channels, planar, kind); kind: "ABC" (x, y, z), "A"/"B"/"C" (one coordinate),
# "mono", "rgb", "bgr", "rgba", "bgra", "confidence"
PIXEL_FORMATS: dict[str, tuple[str, int, bool, str]] = {
    "Coord3D_ABC32f": ("<f4", 3, False, "ABC"),
    "Coord3D_ABC32f_Planar": ("<f4", 3, True, "ABC"),
    "Coord3D_ABC16": ("<u2", 3, False, "ABC"),
    "Coord3D_ABC16_Planar": ("<u2", 3, True, "ABC"),
    "Coord3D_A32f": ("<f4", 1, False, "A"),
    "Coord3D_B32f": ("<f4", 1, False, "B"),
    "Coord3D_C32f": ("<f4", 1, False, "C"),
    "Coord3D_A16": ("<u2", 1, False, "A"),
    "Coord3D_B16": ("<u2", 1, False, "B"),
    "Coord3D_C16": ("<u2", 1, False, "C"),
    "Coord3D_C8": ("u1", 1, False, "C"),
    "Mono8": ("u1", 1, False, "mono"),
    "Mono16": ("<u2", 1, False, "mono"),
    "RGB8": ("u1", 3, False, "rgb"),
    "BGR8": ("u1", 3, False, "bgr"),
    "RGBa8": ("u1", 4, False, "rgba"),
    "BGRa8": ("u1", 4, False, "bgra"),
    "Confidence8": ("u1", 1, False, "confidence"),
    "Confidence16": ("<u2", 1, False, "confidence"),
}
# PFNC codes of the formats above (as Aravis reports them in buffers)
PFNC_CODES = {
    0x026000C0: "Coord3D_ABC32f", 0x026000C1: "Coord3D_ABC32f_Planar", 0x023000B9: "Coord3D_ABC16",
    0x023000BA: "Coord3D_ABC16_Planar", 0x012000BD: "Coord3D_A32f", 0x012000BE: "Coord3D_B32f",
    0x012000BF: "Coord3D_C32f", 0x011000B6: "Coord3D_A16", 0x011000B7: "Coord3D_B16", 0x011000B8: "Coord3D_C16",
    0x010800B1: "Coord3D_C8", 0x01080001: "Mono8", 0x01100007: "Mono16", 0x02180014: "RGB8", 0x02180015: "BGR8",
    0x02200016: "RGBa8", 0x02200017: "BGRa8", 0x010800C6: "Confidence8", 0x011000C7: "Confidence16",
}
# config component name -> GenICam ComponentSelector entry
COMPONENTS = {"intensity": "Intensity", "range": "Range", "confidence": "Confidence"}
DISTANCE_UNITS_M = {"Millimeter": 0.001, "Meter": 1.0, "Inch": 0.0254, "Micrometer": 1e-6, "Centimeter": 0.01}


@dataclass
class Scan3d:
    """Scan3d scaling: ``scale``/``offset`` per coordinate A, B, C in distance units, ``unit_m`` metres
    per distance unit, ``invalid_value`` the raw C value of a missing measurement (None: none)."""

    unit_m: float = 0.001
    scale: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    invalid_value: float | None = None


def read_scan3d_coordinates(s: Scan3d, select, get) -> Scan3d:
    """Fill ``s`` with the device's scale, offset (and, for C, invalid value) of each coordinate
    A, B, C: ``select(coordinate)`` points Scan3dCoordinateSelector at "CoordinateA"... (False:
    skip that coordinate), ``get(feature, default)`` reads a feature of the selected one."""
    for i, coord in enumerate(("CoordinateA", "CoordinateB", "CoordinateC")):
        if not select(coord):
            continue
        s.scale[i] = float(get("Scan3dCoordinateScale", 1.0))
        s.offset[i] = float(get("Scan3dCoordinateOffset", 0.0))
        if coord == "CoordinateC" and get("Scan3dInvalidDataFlag", False):
            s.invalid_value = float(get("Scan3dInvalidDataValue", 0.0))
    return s


def decode_part(data, fmt: str, width: int, height: int) -> np.ndarray:
    """Raw bytes of one image/part -> H x W (x C) array of the format's native type."""
    if fmt not in PIXEL_FORMATS:
        raise DeviceFault(f"pixel format {fmt} is not supported (supported: {', '.join(PIXEL_FORMATS)})")
    dtype, ch, planar, _kind = PIXEL_FORMATS[fmt]
    a = np.frombuffer(data, dtype=dtype)
    need = width * height * ch
    if a.size < need:
        raise DeviceUnavailable(f"{fmt} part of {width}x{height}: {a.size} values, {need} expected (incomplete)")
    a = a[:need]
    if ch == 1:
        return a.reshape(height, width)
    if planar:
        return np.moveaxis(a.reshape(ch, height, width), 0, -1)
    return a.reshape(height, width, ch)


@functools.lru_cache(maxsize=8)
def _rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (u - cx) / fx and (v - cy) / fy grids (float32), cached per intrinsics."""
    v, u = np.indices((intr.height, intr.width), dtype=np.float32)
    return (u - np.float32(intr.cx)) / np.float32(intr.fx), (v - np.float32(intr.cy)) / np.float32(intr.fy)


def _scaled(raw: np.ndarray, scale: float, offset: float, unit_m: float) -> np.ndarray:
    """Raw coordinate values -> float32 metres (q * scale + offset) * unit."""
    if scale == 1.0 and offset == 0.0:
        return np.multiply(raw, np.float32(unit_m), dtype=np.float32)
    out = np.multiply(raw, np.float32(scale * unit_m), dtype=np.float32)
    if offset:
        out += np.float32(offset * unit_m)
    return out


def assemble_frame(parts: list[tuple[str, np.ndarray]], scan3d: Scan3d, *, camera_id: str, stamp: float,
                   intrinsics: Intrinsics | None, max_invalid_fraction: float, mono_as: str = "intensity",
                   depth_scale_m: float = 0.001) -> Frame:
    """Build a Frame from decoded parts [(pixel format, array)].

    Coordinates come from one ABC part or from separate A/B/C parts; a C part alone is a depth
    map (points need ``intrinsics``). Mono parts are intensity, or depth x ``depth_scale_m`` when
    ``mono_as == "depth"`` and no Coord3D part is present. When ``intrinsics`` is None and the
    frame is an organized point grid, a pinhole fit of the grid gives them (meta["intrinsics_source"])."""
    coords: dict[str, np.ndarray] = {}
    abc = None
    intensity = color = confidence = None
    for fmt, a in parts:
        kind = PIXEL_FORMATS[fmt][3]
        if kind == "ABC":
            abc = a
            for i, k in enumerate("ABC"):
                coords[k] = a[..., i]
        elif kind in ("A", "B", "C"):
            coords[kind] = a
        elif kind == "mono":
            intensity = a
        elif kind in ("rgb", "bgr", "rgba", "bgra"):
            c = a[..., :3]
            color = np.ascontiguousarray(c[..., ::-1] if kind.startswith("bgr") else c)
        elif kind == "confidence":
            confidence = a
    meta: dict = {}
    if not coords and intensity is not None and mono_as == "depth":
        z = np.multiply(intensity, np.float32(depth_scale_m), dtype=np.float32)
        meta["depth_from"] = "mono"
        intensity = None
        valid = z > 0
        xy = False
    elif "C" in coords:
        raw_c = coords["C"]
        valid = np.isfinite(raw_c) if raw_c.dtype.kind == "f" else np.ones(raw_c.shape, bool)
        if scan3d.invalid_value is not None:
            valid &= raw_c != np.asarray(scan3d.invalid_value, dtype=raw_c.dtype)
        z = _scaled(raw_c, scan3d.scale[2], scan3d.offset[2], scan3d.unit_m)
        valid &= z > 0
        xy = "A" in coords and "B" in coords
    else:
        raise DeviceFault(f"{camera_id}: buffer has no range data (parts: {', '.join(f for f, _ in parts) or 'none'})")
    z[~valid] = 0
    h, w = z.shape
    idx = np.flatnonzero(valid)
    zv = np.take(z.reshape(-1), idx)      # np.take: much faster than boolean or fancy indexing
    unscaled = scan3d.scale == [1.0, 1.0, 1.0] and scan3d.offset == [0.0, 0.0, 0.0]
    if xy and abc is not None and unscaled:
        # the common float cloud: gather the valid rows once and convert them in place
        points = np.take(abc.reshape(-1, 3), idx, axis=0).astype(np.float32, copy=True)
        points *= np.float32(scan3d.unit_m)
    else:
        points = np.empty((idx.size, 3), np.float32)
        points[:, 2] = zv
    if xy and not (abc is not None and unscaled):
        # gather the valid pixels first, then scale only those
        if abc is not None:
            raw_ab = np.take(abc.reshape(-1, 3), idx, axis=0)
            cols = (raw_ab[:, 0], raw_ab[:, 1])
        else:
            cols = (np.take(coords["A"].reshape(-1), idx), np.take(coords["B"].reshape(-1), idx))
        for i in range(2):
            points[:, i] = _scaled(cols[i], scan3d.scale[i], scan3d.offset[i], scan3d.unit_m)
    if xy:
        if intrinsics is None:
            xyz = np.full((h * w, 3), np.nan, np.float32)
            xyz[idx] = points
            intrinsics = fit_pinhole(xyz.reshape(h, w, 3))
            meta["intrinsics_source"] = "pinhole fit" if intrinsics is not None else "none"
    else:
        if intrinsics is None:
            raise DeviceFault(f"{camera_id}: a depth map needs intrinsics (none from the device or config)")
        if (intrinsics.width, intrinsics.height) != (w, h):
            raise DeviceFault(f"{camera_id}: intrinsics are {intrinsics.width}x{intrinsics.height}, frames {w}x{h}")
        rx, ry = _rays(intrinsics)
        points[:, 0] = np.take(rx.reshape(-1), idx) * zv
        points[:, 1] = np.take(ry.reshape(-1), idx) * zv
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (w, h):
        raise DeviceFault(f"{camera_id}: intrinsics are {intrinsics.width}x{intrinsics.height}, frames {w}x{h}")
    invalid = 1.0 - float(np.count_nonzero(valid)) / valid.size
    meta.update(invalid_fraction=invalid, too_many_invalid=invalid > max_invalid_fraction,
                pixel_formats=[f for f, _ in parts])
    return Frame(points=points, stamp=stamp, camera_id=camera_id, intrinsics=intrinsics, depth=z,
                 intensity=intensity, color=color, confidence=confidence, meta=meta)


# ====================================================================== Aravis (GigE Vision)
def _aravis():
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        raise DeviceFault(f"Aravis 0.8 (gir1.2-aravis-0.8) is not available: {e}") from None
    return Aravis


class GenICam3DCamera(CameraLifecycle):
    """A GenICam 3D camera (structured light, stereo, laser) on GigE Vision through Aravis.

    ``cfg``: cellctl.config.GenICam3DConfig. The camera is found by ``address`` (direct), else
    by ``serial`` or ``user_id`` through discovery. ``configure()`` opens it, checks identity,
    writes ``features`` and ``pixel_format``, reads Scan3d scaling and intrinsics (config >
    Scan3dFocalLength/PrincipalPoint > pinhole fit of the first ABC frame). ``capture(timeout)``
    returns the next complete frame (seconds), DeviceUnavailable when none arrives in time or
    the camera is gone (the next capture reconnects once)."""

    N_BUFFERS = 4

    def __init__(self, name: str, cfg):
        self.name, self.cfg = name, cfg
        self._cam = self._dev = self._stream = None
        self._lock = threading.Lock()
        self._state = "unconfigured"
        self._scan3d = Scan3d()
        self._intr: Intrinsics | None = None
        self._intr_source = "none"
        self._info: dict = {}
        self._lost = False
        self._watch = None
        self._frames = 0
        self._incomplete = 0
        self._timeouts = 0
        self._reconnects = 0
        self._last_invalid = None
        self._flagged = 0

    # ------------------------------------------------------------ helpers
    def _where(self) -> str:
        c = self.cfg
        ids = [f"serial {c.serial}" if c.serial else "", f"user id {c.user_id}" if c.user_id else ""]
        return c.address or ", ".join(i for i in ids if i)

    def _open(self):
        Aravis = _aravis()
        c = self.cfg
        try:
            if c.address:
                return Aravis.Camera.new(c.address)
            Aravis.update_device_list()
            ids = [Aravis.get_device_id(i) for i in range(Aravis.get_n_devices())
                   if Aravis.get_device_protocol(i) == "GigEVision"
                   and (not c.serial or Aravis.get_device_serial_nbr(i) == c.serial)]
        except Exception as e:  # GLib.Error: not reachable / not found
            raise DeviceUnavailable(f"{self.name}: cannot open camera at {self._where()}: {e}") from None
        last = None
        for dev_id in ids:
            try:
                cam = Aravis.Camera.new(dev_id)
                if c.user_id and cam.get_device().get_string_feature_value("DeviceUserID") != c.user_id:
                    continue
                return cam
            except Exception as e:   # busy with another client, or gone since discovery
                last = e
        if last is not None:
            raise DeviceUnavailable(f"{self.name}: camera with {self._where()} found but not opened: {last}")
        raise DeviceUnavailable(f"{self.name}: no GigE Vision camera with {self._where()} found")

    def _feature(self, name: str):
        return self._dev.get_feature(name) is not None

    def _get(self, kind: str, name: str, default=None):
        try:
            if not self._feature(name):
                return default
            return getattr(self._dev, f"get_{kind}_feature_value")(name)
        except Exception:
            return default

    def _set(self, name: str, value) -> None:
        dev = self._dev
        try:
            if not self._feature(name):
                raise DeviceFault(f"{self.name}: the camera has no feature {name}")
            if isinstance(value, bool):
                dev.set_boolean_feature_value(name, value)
            elif isinstance(value, int):
                dev.set_integer_feature_value(name, value)
            elif isinstance(value, float):
                dev.set_float_feature_value(name, value)
            else:
                dev.set_string_feature_value(name, str(value))
        except DeviceFault:
            raise
        except Exception as e:
            raise DeviceFault(f"{self.name}: cannot set {name} = {value!r}: {e}") from None

    def _read_scan3d(self) -> Scan3d:
        unit = self._get("string", "Scan3dDistanceUnit", "Millimeter")
        if unit not in DISTANCE_UNITS_M:
            raise DeviceFault(f"{self.name}: Scan3dDistanceUnit {unit!r} is not supported")
        has_selector = self._feature("Scan3dCoordinateSelector")

        def select(coord: str) -> bool:
            if not has_selector:
                return True          # one set of Scan3d features for every coordinate
            try:
                self._dev.set_string_feature_value("Scan3dCoordinateSelector", coord)
            except Exception:
                return False
            return True

        def get(feature: str, default):
            return self._get("boolean" if feature == "Scan3dInvalidDataFlag" else "float", feature, default)

        return read_scan3d_coordinates(Scan3d(unit_m=DISTANCE_UNITS_M[unit]), select, get)

    def _device_intrinsics(self, w: int, h: int) -> Intrinsics | None:
        f = self._get("float", "Scan3dFocalLength")
        u = self._get("float", "Scan3dPrincipalPointU")
        v = self._get("float", "Scan3dPrincipalPointV")
        if f and f > 0 and u is not None and v is not None:
            aspect = self._get("float", "Scan3dAspectRatio", 1.0) or 1.0
            return Intrinsics(w, h, float(f), float(f) * float(aspect), float(u), float(v))
        return None

    # ------------------------------------------------------------ lifecycle
    def _configure(self) -> None:
        c = self.cfg
        self._close()
        self._cam = self._open()
        self._dev = self._cam.get_device()
        self._lost = False
        self._watch = ac.ControlWatch(self._dev)
        serial = self._get("string", "DeviceSerialNumber") or self._get("string", "DeviceID")
        if c.serial and serial != c.serial:
            raise DeviceFault(f"{self.name}: camera at {self._where()} has serial {serial!r}, config says {c.serial!r}")
        self._info = {"serial": serial, "model": self._get("string", "DeviceModelName"),
                      "vendor": self._get("string", "DeviceVendorName"), "address": c.address}
        offered = []
        try:
            offered = list(self._dev.dup_available_enumeration_feature_values_as_strings("PixelFormat"))
        except Exception:
            pass
        if c.multipart:
            try:
                supported = bool(self._cam.gv_is_multipart_supported())
            except Exception:
                supported = False
            if supported:
                self._cam.gv_set_multipart(True)
            elif self._feature("GevSCCFGMultiPartEnable"):
                self._set("GevSCCFGMultiPartEnable", True)    # the capability bit is not always set
            else:
                raise DeviceFault(f"{self.name}: the camera does not support GigE Vision multipart")
        if c.components is not None:
            self._enable_components(c.components)
        if c.pixel_format not in offered:
            raise DeviceFault(f"{self.name}: the camera does not offer pixel format {c.pixel_format} "
                              f"(it offers: {', '.join(offered) or 'none'})")
        for k, v in c.features.items():
            self._set(k, v)
        self._set("PixelFormat", c.pixel_format)
        if self._feature("AcquisitionMode"):
            self._set("AcquisitionMode", "Continuous")
        if c.packet_size is not None:
            try:
                self._cam.gv_set_packet_size(c.packet_size)
            except Exception as e:
                raise DeviceFault(f"{self.name}: cannot set packet size {c.packet_size}: {e}") from None
        self._scan3d = self._read_scan3d()
        w = int(self._get("integer", "Width"))
        h = int(self._get("integer", "Height"))
        if c.intrinsics is not None:
            self._intr, self._intr_source = Intrinsics.from_json(c.intrinsics), "config"
        else:
            self._intr = self._device_intrinsics(w, h)
            self._intr_source = "device" if self._intr is not None else "none"
        if self._intr is None and PIXEL_FORMATS[c.pixel_format][3] == "C":
            raise DeviceFault(f"{self.name}: {c.pixel_format} is a depth map and the camera reports no "
                              f"Scan3dFocalLength/PrincipalPoint: set intrinsics in the config")
        if self._intr is not None and (self._intr.width, self._intr.height) != (w, h):
            raise DeviceFault(f"{self.name}: intrinsics are {self._intr.width}x{self._intr.height}, "
                              f"the camera streams {w}x{h}")
        self._info.update(width=w, height=h)

    def _enable_components(self, components: list[str]) -> None:
        if not self._feature("ComponentSelector"):
            raise DeviceFault(f"{self.name}: components given but the camera has no ComponentSelector")
        offered = list(self._dev.dup_available_enumeration_feature_values_as_strings("ComponentSelector"))
        missing = [k for k in components if COMPONENTS[k] not in offered]
        if missing:
            raise DeviceFault(f"{self.name}: the camera has no component {missing[0]} (offers {offered})")
        for key, comp in COMPONENTS.items():
            if comp in offered:
                self._set("ComponentSelector", comp)
                if self._get("boolean", "ComponentEnable") != (key in components):
                    self._set("ComponentEnable", key in components)
        self._set("ComponentSelector", "Range")   # PixelFormat and Scan3d features below are the range's

    def activate(self) -> None:
        with self._lock:
            self._activate()

    def _activate(self) -> None:
        if self._cam is None:
            raise DeviceFault(f"{self.name}: activate before configure")
        Aravis = _aravis()
        try:
            self._stream = self._cam.create_stream(None, None)
            payload = self._cam.get_payload()
            for _ in range(self.N_BUFFERS):
                self._stream.push_buffer(Aravis.Buffer.new_allocate(payload))
            self._cam.start_acquisition()
        except Exception as e:
            raise DeviceUnavailable(f"{self.name}: cannot start streaming from {self._where()}: {e}") from None
        self._state = "active"

    def deactivate(self) -> None:
        with self._lock:
            if self._cam is not None and self._state == "active":
                try:
                    self._cam.stop_acquisition()
                except Exception as e:
                    log.warning("%s: stop acquisition: %s", self.name, e)
            self._stream = None
            if self._state == "active":
                self._state = "configured"

    def _gone(self) -> bool:
        return self._lost or (self._watch is not None and self._watch.lost)

    def _close(self) -> None:
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        self._stream = None
        self._dev = None
        self._cam = None

    def status(self) -> dict:
        stats = {}
        if self._stream is not None:
            try:
                resent, missing = self._stream.get_statistics()[:2]
                stats = {"resent_packets": int(resent), "missing_packets": int(missing)}
            except Exception:
                pass
        return {"name": self.name, "type": "genicam3d_aravis", "state": self._state, **self._info,
                "pixel_format": self.cfg.pixel_format, "frames": self._frames, "incomplete_buffers": self._incomplete,
                "timeouts": self._timeouts, "reconnects": self._reconnects, "connection_lost": self._gone(),
                "intrinsics_source": self._intr_source, "last_invalid_fraction": self._last_invalid,
                "frames_flagged_invalid": self._flagged, **stats}

    # ------------------------------------------------------------ frames
    def capture(self, *, timeout: float = 5.0) -> Frame:
        """Next complete frame, taken after the call (older queued frames are dropped). Seconds."""
        with self._lock:
            self._require_active()
            if self._gone():
                self._reconnect()
            return self._capture(timeout)

    def _reconnect(self) -> None:
        self._reconnects += 1
        log.warning("%s: connection to %s lost; reconnecting", self.name, self._where())
        try:
            self._configure()
            self._activate()
        except (DeviceUnavailable, DeviceFault):
            self._close()            # release the control channel: another client may take the camera
            self._state = "active"   # stay active so that a later capture retries
            self._lost = True
            raise

    def _capture(self, timeout: float) -> Frame:
        Aravis = _aravis()
        stream = self._stream
        while True:   # drop buffers that were queued before this call
            b = stream.try_pop_buffer()
            if b is None:
                break
            stream.push_buffer(b)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            gone = self._gone()
            if left <= 0 or gone:
                self._timeouts += 1
                why = "the camera stopped answering" if gone else f"no complete frame within {timeout:.3g} s"
                self._lost = True    # the next capture reconnects (the camera may have restarted)
                raise DeviceUnavailable(f"{self.name}: {why} ({self._where()})")
            b = stream.timeout_pop_buffer(int(min(left, 0.5) * 1e6))
            if b is None:
                continue
            try:
                if b.get_status() != Aravis.BufferStatus.SUCCESS:
                    self._incomplete += 1
                    continue
                parts = self._parts(b, Aravis)
                stamp = b.get_system_timestamp() / 1e9 or time.time()
            finally:
                stream.push_buffer(b)
            frame = assemble_frame(parts, self._scan3d, camera_id=self.name, stamp=stamp, intrinsics=self._intr,
                                   max_invalid_fraction=self.cfg.max_invalid_fraction)
            if self._intr is None and frame.intrinsics is not None:
                self._intr, self._intr_source = frame.intrinsics, "pinhole fit"
            self._count_frame(frame.meta["invalid_fraction"], frame.meta["too_many_invalid"])
            frame.meta["intrinsics_source"] = self._intr_source
            return frame

    def _parts(self, b, Aravis) -> list[tuple[str, np.ndarray]]:
        out = []
        if b.get_payload_type() == Aravis.BufferPayloadType.MULTIPART:
            for i in range(b.get_n_parts()):
                fmt = PFNC_CODES.get(b.get_part_pixel_format(i))
                if fmt is None:
                    continue
                out.append((fmt, decode_part(bytes(b.get_part_data(i)), fmt, b.get_part_width(i),
                                             b.get_part_height(i)).copy()))
        else:
            code = b.get_image_pixel_format()
            fmt = PFNC_CODES.get(code)
            if fmt is None:
                raise DeviceFault(f"{self.name}: buffer pixel format 0x{code:08x} is not supported")
            out.append((fmt, decode_part(bytes(b.get_data()), fmt, b.get_image_width(), b.get_image_height()).copy()))
        return out


# ====================================================================== GenTL (harvesters)
class GenTLCamera(CameraLifecycle):
    """Any GenTL producer (.cti) through harvesters.

    ``cfg``: cellctl.config.GenTLConfig. The device is chosen by ``serial`` or ``index``;
    ``components`` are enabled through ComponentSelector/ComponentEnable when the device has them;
    Coord3D parts are scaled by the remote device's Scan3d features; a plain Mono image (the
    simulated producer's) is depth x ``depth_scale_m`` (``mono_as: depth``) or intensity."""

    def __init__(self, name: str, cfg):
        self.name, self.cfg = name, cfg
        self._h = self._ia = None
        self._lock = threading.Lock()
        self._state = "unconfigured"
        self._scan3d = Scan3d()
        self._intr: Intrinsics | None = None
        self._info: dict = {}
        self._frames = 0
        self._timeouts = 0
        self._last_invalid = None
        self._flagged = 0

    def _node(self, name: str):
        nm = self._ia.remote_device.node_map
        return getattr(nm, name) if nm.has_node(name) else None

    def _get(self, name: str, default=None):
        n = self._node(name)
        if n is None:
            return default
        try:
            return n.value
        except Exception:
            return default

    def _set(self, name: str, value) -> None:
        n = self._node(name)
        if n is None:
            raise DeviceFault(f"{self.name}: the device has no feature {name}")
        try:
            n.value = value
        except Exception as e:
            raise DeviceFault(f"{self.name}: cannot set {name} = {value!r}: {e}") from None

    def configure(self) -> None:
        from pathlib import Path
        c = self.cfg
        cti = Path(c.cti).expanduser()
        if not cti.is_file():
            raise DeviceFault(f"{self.name}: GenTL producer not found: {cti}")
        try:
            from harvesters.core import Harvester
        except ImportError as e:
            raise DeviceFault(f"{self.name}: harvesters is not installed: {e}") from None
        with self._lock:
            self._close()
            self._state = "unconfigured"     # nothing is open until the device is set up again
            h = Harvester()
            try:
                h.add_file(str(cti), check_existence=True, check_validity=True)
                h.update()
            except Exception as e:
                h.reset()
                raise DeviceFault(f"{self.name}: cannot load GenTL producer {cti}: {e}") from None
            infos = list(h.device_info_list)
            if c.serial is not None:
                pick = [i for i, d in enumerate(infos) if str(d.serial_number) == c.serial]
                where = f"serial {c.serial}"
            else:
                pick = [c.index] if c.index < len(infos) else []
                where = f"index {c.index}"
            if not pick:
                have = ", ".join(str(d.serial_number) for d in infos) or "none"
                h.reset()
                raise DeviceUnavailable(f"{self.name}: no GenTL device with {where} from {cti.name} "
                                        f"(serials: {have})")
            try:
                self._ia = h.create(pick[0])
            except Exception as e:
                h.reset()
                raise DeviceUnavailable(f"{self.name}: cannot open GenTL device {where}: {e}") from None
            self._h = h
            d = infos[pick[0]]
            self._info = {"serial": str(d.serial_number), "model": d.model, "vendor": d.vendor, "device_id": d.id_}
            try:
                self._setup()
            except Exception:
                self._close()
                raise
            self._state = "configured"

    def _setup(self) -> None:
        c = self.cfg
        if self._node("GenDCStreamingMode") is not None:
            self._set("GenDCStreamingMode", "Off")     # harvesters parses multipart, not GenDC containers
        if c.components is not None:
            sel = self._node("ComponentSelector")
            if sel is None:
                raise DeviceFault(f"{self.name}: components given but the device has no ComponentSelector")
            offered = list(sel.symbolics)
            for key, want in COMPONENTS.items():
                if want not in offered:
                    continue
                self._set("ComponentSelector", want)
                on = key in c.components
                if self._get("ComponentEnable") == on:
                    continue
                try:
                    self._node("ComponentEnable").value = on
                except Exception as e:
                    if on:
                        raise DeviceFault(f"{self.name}: cannot enable component {key}: {e}") from None
                    log.info("%s: component %s cannot be disabled; its part is ignored", self.name, key)
            missing = [k for k in c.components if COMPONENTS[k] not in offered]
            if missing:
                raise DeviceFault(f"{self.name}: the device has no component {missing[0]} (offers {offered})")
        for k, v in c.features.items():
            self._set(k, v)
        if c.pixel_format is not None:
            pf = self._node("PixelFormat")
            offered = list(pf.symbolics) if pf is not None else []
            if c.pixel_format not in offered:
                raise DeviceFault(f"{self.name}: the device does not offer pixel format {c.pixel_format} "
                                  f"(it offers: {', '.join(offered) or 'none'})")
            if c.pixel_format not in PIXEL_FORMATS:
                raise DeviceFault(f"{self.name}: pixel format {c.pixel_format} cannot be converted "
                                  f"(supported: {', '.join(PIXEL_FORMATS)})")
            self._set("PixelFormat", c.pixel_format)
        unit = self._get("Scan3dDistanceUnit", "Millimeter")
        s = Scan3d(unit_m=DISTANCE_UNITS_M.get(unit, 0.001))
        if self._node("Scan3dCoordinateSelector") is not None:
            if self._node("ComponentSelector") is not None and "Range" in self._node("ComponentSelector").symbolics:
                self._set("ComponentSelector", "Range")

            def select(coord: str) -> bool:
                try:
                    self._node("Scan3dCoordinateSelector").value = coord
                except Exception:
                    return False
                return True

            read_scan3d_coordinates(s, select, self._get)
        self._scan3d = s
        self._intr = Intrinsics.from_json(c.intrinsics) if c.intrinsics is not None else None
        if (self._intr is None and c.mono_as == "depth" and c.pixel_format in ("Mono8", "Mono16")
                and "range" not in (c.components or [])):
            raise DeviceFault(f"{self.name}: {c.pixel_format} images used as depth need intrinsics in the config")

    def activate(self) -> None:
        with self._lock:
            if self._ia is None:
                raise DeviceFault(f"{self.name}: activate before configure")
            try:
                self._ia.start()
            except Exception as e:
                raise DeviceUnavailable(f"{self.name}: cannot start acquisition: {e}") from None
            self._state = "active"

    def deactivate(self) -> None:
        with self._lock:
            if self._ia is not None and self._state == "active":
                try:
                    self._ia.stop()
                except Exception as e:
                    log.warning("%s: stop: %s", self.name, e)
                self._state = "configured"

    def _close(self) -> None:
        if self._ia is not None:
            try:
                self._ia.destroy()
            except Exception:
                pass
        if self._h is not None:
            try:
                self._h.reset()
            except Exception:
                pass
        self._ia = self._h = None

    def status(self) -> dict:
        return {"name": self.name, "type": "gentl", "state": self._state, **self._info, "cti": self.cfg.cti,
                "frames": self._frames, "timeouts": self._timeouts, "last_invalid_fraction": self._last_invalid,
                "frames_flagged_invalid": self._flagged}

    def capture(self, *, timeout: float = 5.0) -> Frame:
        """Next frame (seconds). DeviceUnavailable when none arrives in time."""
        with self._lock:
            self._require_active()
            parts = []
            frame_id = None
            try:
                for _ in range(self._ia.num_buffers + 1):   # drop frames queued before this call
                    old = self._ia.try_fetch(timeout=0.002)
                    if old is None:
                        break
                    old.queue()
                with self._ia.fetch(timeout=timeout) as buf:
                    try:
                        frame_id = int(buf.frame_id)
                    except Exception:
                        frame_id = None
                    # the buffer goes back to the producer when the block ends: copy inside it
                    for comp in buf.payload.components:
                        fmt = comp.data_format
                        if fmt not in PIXEL_FORMATS:
                            log.debug("%s: skipping part in %s", self.name, fmt)
                            continue
                        a = decode_part(np.asarray(comp.data).tobytes(), fmt, comp.width, comp.height)
                        parts.append((fmt, a.copy()))
            except DeviceFault:
                raise
            except DeviceUnavailable:
                raise
            except Exception as e:
                self._timeouts += 1
                raise DeviceUnavailable(f"{self.name}: no frame within {timeout:.3g} s: {type(e).__name__} {e}") from None
            frame = assemble_frame(parts, self._scan3d, camera_id=self.name, stamp=time.time(),
                                   intrinsics=self._intr, max_invalid_fraction=self.cfg.max_invalid_fraction,
                                   mono_as=self.cfg.mono_as, depth_scale_m=self.cfg.depth_scale_m)
            frame.meta["frame_id"] = frame_id
            self._count_frame(frame.meta["invalid_fraction"], frame.meta["too_many_invalid"])
            return frame
