"""Basler blaze ToF camera (and blaze-like GenICam 3D cameras) over GigE Vision through Aravis:
depth (Coord3D_C16 scaled to metres), intensity and confidence as one Frame."""
from __future__ import annotations

import threading
import time

import numpy as np

from cellctl.config import BlazeAravisConfig
from cellctl.drivers.camera import aravis_common as ac
from cellctl.errors import DeviceError, DeviceFault, DeviceUnavailable
from cellctl.frame import Frame, Intrinsics

COMPONENT_NAMES = {"range": "Range", "intensity": "Intensity", "confidence": "Confidence"}
ORDER = ("range", "intensity", "confidence")
# pixel formats the driver converts, per component
FORMATS = {
    "range": ("Coord3D_C16", "Coord3D_C32f", "Mono16"),
    "intensity": ("Mono8", "Mono16"),
    "confidence": ("Confidence8", "Confidence16", "Mono8", "Mono16"),
}
# config key -> (feature names tried in order)
FEATURES = {
    "operating_mode": ("OperatingMode",),
    "exposure_us": ("ExposureTime", "ExposureTimeAbs"),
    "confidence_threshold": ("ConfidenceThreshold",),
    "depth_min_mm": ("DepthMin",),
    "depth_max_mm": ("DepthMax",),
    "frame_rate": ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"),
    "packet_size": ("GevSCPSPacketSize",),
    "multipart": ("GevSCCFGMultiPartEnable",),
}


class BlazeCamera:
    """Camera driver (drivers.base.Camera). ``configure()`` finds the camera (by address directly,
    else by discovery on serial / user id), writes the configured features, selects components and
    reads the Coord3D scaling and intrinsics; ``activate()`` starts acquisition; ``capture()``
    returns a Frame with depth in metres (0 = invalid), valid points N x 3 float32 (camera frame),
    intensity and confidence (uint16). A camera that vanishes gives DeviceUnavailable; the next
    capture reconnects."""

    def __init__(self, name: str, cfg: BlazeAravisConfig):
        self.name = name
        self.cfg = cfg
        self._lock = threading.RLock()
        self._cam = None
        self._dev = None
        self._feats: ac.Features | None = None
        self._stream = None
        self._info: dict = {}
        self._active = False
        self._acquiring = False
        self._watch: ac.ControlWatch | None = None
        self._configured = False
        self._intr: Intrinsics | None = None
        self._grid = None
        self._scale_mm = 1.0
        self._offset_mm = 0.0
        self._invalid_value: float | None = 0.0
        self._formats: dict[str, int] = {}
        self._components = [c for c in ORDER if c in cfg.components]
        self._multicomponent = True
        self._software_trigger = False
        self._stats_before: dict[str, int] = {}
        self.frames = 0
        self.incomplete = 0
        self.reconnects = 0
        self.last_error = ""
        self.last_invalid_fraction: float | None = None
        self.last_too_many_invalid = False
        self.applied: dict[str, object] = {}

    # ------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Connect, check identity, apply features. DeviceUnavailable if absent, DeviceFault if the
        device is the wrong one, lacks a configured feature or sends a pixel format we cannot convert."""
        with self._lock:
            self._connect(self.cfg.timeout)
            self._configured = True

    def activate(self) -> None:
        with self._lock:
            if self._cam is None:
                self._connect(self.cfg.timeout)
            self._start()
            self._active = True

    def deactivate(self) -> None:
        with self._lock:
            self._active = False
            self._stop()

    def cleanup(self) -> None:
        with self._lock:
            self._active = False
            self._release()
            self._configured = False

    def shutdown(self) -> None:
        try:
            self.cleanup()
        except Exception:
            pass

    def status(self) -> dict:
        with self._lock:
            stats = self._stream_stats()
            return {"type": "blaze_aravis", "name": self.name, "connected": self._cam is not None,
                    "acquiring": self._acquiring, "serial": self._info.get("serial"),
                    "address": self._info.get("address") or self.cfg.address,
                    "model": self._info.get("model"), "components": list(self._components),
                    "frames": self.frames, "incomplete_frames": self.incomplete, "reconnects": self.reconnects,
                    "invalid_fraction": self.last_invalid_fraction, "too_many_invalid": self.last_too_many_invalid,
                    "last_error": self.last_error, "features": dict(self.applied),
                    "resend_requests": stats.get("n_resend_requests", 0),
                    "resent_packets": stats.get("n_resent_packets", 0),
                    "missing_packets": stats.get("n_missing_packets", 0), "stream": stats}

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intr

    # ------------------------------------------------------------ connection
    def _who(self) -> str:
        return f"camera {self.name!r} ({ac.describe(self.cfg.serial, self.cfg.user_id, self.cfg.address)})"

    def _connect(self, timeout: float) -> None:
        A = ac.aravis()
        cam, info = ac.open_camera(serial=self.cfg.serial, user_id=self.cfg.user_id, address=self.cfg.address,
                                   timeout=timeout, interface_address=self.cfg.interface_address)
        self._cam, self._info = cam, info
        self._dev = cam.get_device()
        self._feats = ac.Features(self._dev)
        self._watch = ac.ControlWatch(self._dev)
        if isinstance(self._dev, A.GvDevice) and not self._dev.is_controller():
            self._release()
            raise DeviceUnavailable(f"{self._who()}: another application controls the camera")
        try:
            self._apply_features()
            self._select_components()
            self._read_scan3d()
            self._setup_trigger()
            if isinstance(self._dev, A.GvDevice):
                self._dev.set_packet_size_adjustment(A.GvPacketSizeAdjustment.NEVER)
            self._create_stream()
        except Exception:
            self._release()
            raise

    @property
    def _lost(self) -> bool:
        return self._watch is not None and self._watch.lost

    def _apply_features(self) -> None:
        f = self._feats
        missing, applied = [], {}
        for key, names in FEATURES.items():
            value = getattr(self.cfg, key)
            if value is None:
                continue
            name = next((n for n in names if f.has(n)), None)
            if name is None:
                missing.append(f"{key} -> {'/'.join(names)}")
                continue
            if key == "frame_rate" and f.has("AcquisitionFrameRateEnable"):
                f.set("AcquisitionFrameRateEnable", True)
            f.set(name, value)
            applied[name] = f.get(name)
        if missing:
            raise DeviceFault(f"{self._who()}: device lacks features for config keys: {'; '.join(missing)}")
        self.applied = applied

    def _select_components(self) -> None:
        f = self._feats
        self._formats = {}
        if f.has("ComponentSelector") and f.has("ComponentEnable"):
            self._multicomponent = True
            available = list(f.dev.dup_available_enumeration_feature_values_as_strings("ComponentSelector") or [])
            for comp in ORDER:
                gname = COMPONENT_NAMES[comp]
                if gname not in available:
                    if comp in self._components:
                        raise DeviceFault(f"{self._who()}: no component {gname} (has {', '.join(available)})")
                    continue
                f.set("ComponentSelector", gname)
                f.set("ComponentEnable", comp in self._components)
                if comp in self._components:
                    self._formats[comp] = ac.PIXEL_FORMATS.get(f.get("PixelFormat"), 0) or int(
                        f.dev.get_integer_feature_value("PixelFormat"))
            f.set("ComponentSelector", COMPONENT_NAMES[self._components[0]])
        else:
            self._multicomponent = False
            if self._components != ["range"]:
                raise DeviceFault(f"{self._who()}: device has no ComponentSelector/ComponentEnable; "
                                  f"configure components: [range]")
            self._formats["range"] = ac.PIXEL_FORMATS.get(f.get("PixelFormat"), 0)
        for comp, pf in self._formats.items():
            name = ac.pixel_format_name(pf)
            if name not in FORMATS[comp]:
                raise DeviceFault(f"{self._who()}: {comp} pixel format {name} cannot be converted "
                                  f"(supported: {', '.join(FORMATS[comp])})")

    def _read_scan3d(self) -> None:
        f = self._feats
        if f.has("Scan3dCoordinateSelector"):
            try:
                f.set("Scan3dCoordinateSelector", "CoordinateC")
            except DeviceError:
                pass
        unit = f.get_or("Scan3dDistanceUnit", "Millimeter")
        if unit != "Millimeter":
            raise DeviceFault(f"{self._who()}: Scan3dDistanceUnit {unit} is not supported (Millimeter only)")
        self._scale_mm = float(f.get_or("Scan3dCoordinateScale", 1.0))
        self._offset_mm = float(f.get_or("Scan3dCoordinateOffset", 0.0))
        flag = f.get_or("Scan3dInvalidDataFlag", True)
        self._invalid_value = float(f.get_or("Scan3dInvalidDataValue", 0.0)) if flag else None
        w, h = int(f.get("Width")), int(f.get("Height"))
        if self.cfg.intrinsics is not None:
            intr = Intrinsics.from_json(self.cfg.intrinsics)
            if (intr.width, intr.height) != (w, h):
                raise DeviceFault(f"{self._who()}: config intrinsics are {intr.width}x{intr.height}, "
                                  f"the camera sends {w}x{h}")
            self._intr = intr
        elif f.has("Scan3dFocalLength") and f.has("Scan3dPrincipalPointU") and f.has("Scan3dPrincipalPointV"):
            fl = float(f.get("Scan3dFocalLength"))
            self._intr = Intrinsics(w, h, fl, fl, float(f.get("Scan3dPrincipalPointU")),
                                    float(f.get("Scan3dPrincipalPointV")))
        else:
            raise DeviceFault(f"{self._who()}: camera reports no Scan3dFocalLength/PrincipalPoint; "
                              f"give intrinsics in the config")

    def _setup_trigger(self) -> None:
        f = self._feats
        want_sw = self.cfg.trigger == "software"
        can_sw = f.has("TriggerMode") and f.has("TriggerSoftware") and f.has("TriggerSource")
        if want_sw and not can_sw:
            raise DeviceFault(f"{self._who()}: no software trigger (TriggerMode/TriggerSource/TriggerSoftware); "
                              f"use trigger: free_run")
        if f.has("TriggerSelector"):
            try:
                f.set("TriggerSelector", "FrameStart")
            except DeviceError:
                pass
        if f.has("TriggerMode"):
            f.set("TriggerMode", "On" if want_sw else "Off")
        if want_sw:
            f.set("TriggerSource", "Software")
        self._software_trigger = want_sw

    def _create_stream(self) -> None:
        A = ac.aravis()
        from gi.repository import GLib
        w, h = self._intr.width, self._intr.height
        size = sum(w * h * ac.bits_per_pixel(pf) // 8 for pf in self._formats.values())   # multipart: all parts
        try:
            size = max(size, int(self._cam.get_payload()))
            stream = self._cam.create_stream(None, None)
        except GLib.Error as e:
            raise DeviceUnavailable(f"{self._who()}: cannot open the stream: {e.message}") from None
        if stream is None:
            raise DeviceUnavailable(f"{self._who()}: cannot open the stream")
        for _ in range(self.cfg.buffers):
            stream.push_buffer(A.Buffer.new_allocate(size))
        self._stream = stream

    def _start(self) -> None:
        from gi.repository import GLib
        if not self._acquiring:
            try:
                self._feats.set("AcquisitionMode", "Continuous") if self._feats.has("AcquisitionMode") else None
                self._cam.start_acquisition()
            except (GLib.Error, DeviceError) as e:
                raise DeviceUnavailable(f"{self._who()}: cannot start acquisition: {e}") from None
            self._acquiring = True

    def _stop(self) -> None:
        if self._acquiring and self._cam is not None:
            try:
                self._cam.stop_acquisition()
            except Exception:
                pass
        self._acquiring = False

    def _stream_stats(self) -> dict:
        now = ac.stream_statistics(self._stream)
        keys = set(now) | set(self._stats_before)
        return {k: self._stats_before.get(k, 0) + now.get(k, 0) for k in keys}

    def _release(self, gone: bool = False) -> None:
        """Drop the camera. ``gone``: it no longer answers, so skip the stop command and let the
        GVCP timeouts of Aravis' own clean-up run out in a background thread."""
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        self._stats_before = self._stream_stats()
        if gone:
            self._acquiring = False
            ac.release_in_background(self._stream, self._cam)
        else:
            self._stop()
        self._stream = None
        self._feats = None
        self._dev = None
        self._cam = None

    def _lose(self, why: str) -> DeviceUnavailable:
        self.last_error = why
        self._release(gone=True)
        return DeviceUnavailable(why)

    # ------------------------------------------------------------ capture
    def capture(self, *, timeout: float | None = None) -> Frame:
        """Next complete frame. timeout in seconds (config ``timeout`` by default). Raises
        DeviceUnavailable on timeout or when the camera is gone (the next call reconnects)."""
        timeout = self.cfg.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        with self._lock:
            if self._cam is None:
                if not self._configured and not self._active:
                    raise DeviceError(f"{self._who()}: capture before configure()")
                try:
                    self._connect(max(0.5, deadline - time.monotonic()))
                    self.reconnects += 1
                except DeviceUnavailable as e:
                    self.last_error = str(e)
                    raise
            if not self._acquiring:
                self._start()
            try:
                parts = self._grab(deadline)
            except DeviceUnavailable:
                raise
            except DeviceError as e:
                raise self._lose(f"{self._who()}: {e}") from None
            return self._to_frame(parts)

    def _grab(self, deadline: float) -> dict:
        st = self._stream
        # drop buffers that were waiting from before this call
        while True:
            b = st.try_pop_buffer()
            if b is None:
                break
            st.push_buffer(b)
        if self._software_trigger:
            self._trigger()
        want = self._components
        group: dict = {}
        expect_id = None
        last_activity = time.monotonic()
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or self._lost:
                return self._timed_out()
            b = st.timeout_pop_buffer(int(min(left, 0.25) * 1e6))
            if b is None:
                if self._software_trigger and time.monotonic() - last_activity > 1.0:
                    self._trigger()          # a trigger can merge with one in flight: ask again
                    last_activity = time.monotonic()
                continue
            last_activity = time.monotonic()
            try:
                status = b.get_status()
                A = ac.aravis()
                if status != A.BufferStatus.SUCCESS:
                    self.incomplete += 1
                    group, expect_id = {}, None
                    if self._software_trigger:
                        self._trigger()      # ask again for a complete frame
                    continue
                if b.get_payload_type() in (A.BufferPayloadType.MULTIPART,) or b.get_n_parts() > 1:
                    parts = self._multipart(b)
                    if all(c in parts for c in want):
                        return parts
                    continue
                pf = b.get_image_pixel_format()
                comp = self._component_of(pf, group)
                if comp is None:
                    continue
                fid = b.get_frame_id()
                if comp == want[0]:
                    group, expect_id = {}, fid
                elif expect_id is None or fid != expect_id + len(group):
                    group, expect_id = {}, None
                    continue
                group[comp] = (ac.buffer_array(b.get_data(), pf, b.get_image_width(), b.get_image_height()), pf,
                               b.get_system_timestamp(), fid)
                if len(group) == len(want):
                    return group
            finally:
                st.push_buffer(b)

    def _trigger(self) -> None:
        try:
            self._feats.execute("TriggerSoftware")
        except DeviceUnavailable as e:
            raise self._lose(f"{self._who()}: lost ({e})") from None

    def _component_of(self, pf: int, group: dict) -> str | None:
        for comp in self._components:
            if self._formats.get(comp) == pf and comp not in group:
                return comp
        for comp in self._components:
            if self._formats.get(comp) == pf:
                return comp
        return None

    def _multipart(self, b) -> dict:
        out = {}
        for i in range(b.get_n_parts()):
            pf = b.get_part_pixel_format(i)
            comp = self._component_of(pf, out)
            if comp is None:
                continue
            data = b.get_part_data(i)
            out[comp] = (ac.buffer_array(data, pf, b.get_part_width(i), b.get_part_height(i)), pf,
                         b.get_system_timestamp(), b.get_frame_id())
        return out

    def _timed_out(self):
        if self._lost:
            raise self._lose(f"{self._who()}: control connection lost")
        # is the camera still there? a register read over GVCP tells
        try:
            self._dev.get_integer_feature_value("Width")
        except Exception as e:
            raise self._lose(f"{self._who()}: camera not responding ({e})") from None
        self.last_error = f"{self._who()}: no complete frame within the timeout"
        raise DeviceUnavailable(self.last_error)

    def _points(self, depth: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """Valid points N x 3 float32 (same as cellctl.frame.depth_to_points, with the per-pixel
        ray slopes cached for the camera's intrinsics). ``idx``: flat indices of the valid pixels
        when the caller has them already."""
        intr = self._intr
        if self._grid is None or self._grid[0] != intr:
            gx = np.tile((np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx),
                         intr.height)
            gy = np.repeat((np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy),
                           intr.width)
            self._grid = (intr, gx, gy)
        _, gx, gy = self._grid
        z = depth.ravel()
        if idx is None:
            idx = np.flatnonzero(z)
        zz = z[idx]
        out = np.empty((len(idx), 3), np.float32)
        np.multiply(gx[idx], zz, out=out[:, 0])
        np.multiply(gy[idx], zz, out=out[:, 1])
        out[:, 2] = zz
        return out

    def _to_frame(self, parts: dict) -> Frame:
        intr = self._intr
        raw, pf, stamp_ns, fid = parts["range"] if "range" in parts else (None, None, None, None)
        depth = None
        valid = None
        intensity = parts.get("intensity", (None,))[0]
        confidence = parts.get("confidence", (None,))[0]
        if raw is not None:
            # one validity mask (invalid value, non-positive or NaN depth, low confidence), one pass
            name = ac.pixel_format_name(pf)
            depth = raw * np.float32(self._scale_mm / 1000.0)
            if self._offset_mm:
                depth += np.float32(self._offset_mm / 1000.0)
            valid = depth > 0                            # False for NaN too
            if self._invalid_value is not None:
                valid &= raw != (np.float32(self._invalid_value) if name.endswith("32f") else int(self._invalid_value))
            if confidence is not None and self.cfg.min_confidence is not None:
                valid &= confidence >= self.cfg.min_confidence
            if name.endswith("32f"):
                depth = np.where(valid, depth, np.float32(0))     # a product would keep NaN
            else:
                np.multiply(depth, valid, out=depth)              # integer raw data: no NaN
        if stamp_ns is None:
            first = next(iter(parts.values()))
            stamp_ns, fid = first[2], first[3]
        meta = {"frame_id": int(fid), "serial": self._info.get("serial"),
                "pixel_formats": {c: ac.pixel_format_name(p[1]) for c, p in parts.items()}}
        if depth is not None:
            idx = np.flatnonzero(valid)
            frac = 1.0 - len(idx) / depth.size
            meta["invalid_fraction"] = frac
            meta["too_many_invalid"] = frac > self.cfg.max_invalid_fraction
            self.last_invalid_fraction, self.last_too_many_invalid = frac, meta["too_many_invalid"]
            points = self._points(depth, idx)
        else:
            points = np.zeros((0, 3), np.float32)
        self.frames += 1
        self.last_error = ""
        stamp = stamp_ns / 1e9 if stamp_ns else time.time()
        return Frame(points=points, stamp=stamp, camera_id=self.name, intrinsics=intr, depth=depth,
                     intensity=intensity, confidence=confidence, meta=meta)
