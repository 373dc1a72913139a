"""Shared Aravis (GenICam over GigE Vision / USB3 Vision) helpers for camera drivers: loading the
library, finding a device by serial / user id / IP, typed feature access, buffers and stream
statistics. Nothing here is specific to one camera model."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from cellctl.errors import DeviceFault, DeviceUnavailable

# PFNC pixel formats by name (the ones 3D camera drivers meet)
PIXEL_FORMATS = {
    "Mono8": 0x01080001,
    "Mono12": 0x01100005,
    "Mono16": 0x01100007,
    "Coord3D_A16": 0x011000B6,
    "Coord3D_B16": 0x011000B7,
    "Coord3D_C16": 0x011000B8,
    "Coord3D_A32f": 0x012000BD,
    "Coord3D_B32f": 0x012000BE,
    "Coord3D_C32f": 0x012000BF,
    "Coord3D_ABC16": 0x023000B9,
    "Coord3D_ABC32f": 0x026000C0,
    "Confidence1": 0x010800C4,
    "Confidence8": 0x010800C6,
    "Confidence16": 0x011000C7,
    "Confidence32f": 0x012000C8,
}
PIXEL_FORMAT_NAMES = {v: k for k, v in PIXEL_FORMATS.items()}

_lock = threading.Lock()
_aravis = None


def pixel_format_name(value: int) -> str:
    return PIXEL_FORMAT_NAMES.get(int(value), f"0x{int(value):08x}")


def bits_per_pixel(value: int) -> int:
    """PFNC: bits 16..23 of the pixel format code hold the bits per pixel."""
    return (int(value) >> 16) & 0xFF


def aravis():
    """The Aravis 0.8 GI module. Raises DeviceUnavailable when PyGObject or the typelib is missing."""
    global _aravis
    with _lock:
        if _aravis is None:
            try:
                import gi
                gi.require_version("Aravis", "0.8")
                from gi.repository import Aravis
            except (ImportError, ValueError) as e:
                raise DeviceUnavailable(f"Aravis 0.8 is not available (PyGObject + gir1.2-aravis-0.8): {e}") from None
            _aravis = Aravis
        return _aravis


@dataclass(frozen=True)
class DeviceInfo:
    """One discovered device."""

    id: str
    address: str
    serial: str
    vendor: str
    model: str
    protocol: str


def discover() -> list[DeviceInfo]:
    """Broadcast discovery on every interface (GigE Vision) and USB enumeration; takes about 1 s."""
    Aravis = aravis()
    with _lock:
        Aravis.update_device_list()
        out = []
        for i in range(Aravis.get_n_devices()):
            out.append(DeviceInfo(Aravis.get_device_id(i) or "", Aravis.get_device_address(i) or "",
                                  Aravis.get_device_serial_nbr(i) or "", Aravis.get_device_vendor(i) or "",
                                  Aravis.get_device_model(i) or "", Aravis.get_device_protocol(i) or ""))
    return out


GVCP_PORT = 3956


def _discovery_sockets(interface_address: str | None) -> list:
    import socket

    socks = []

    def make(bind_addr: str, device: str | None = None):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            if device is not None:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_BINDTODEVICE, device.encode())
            s.bind((bind_addr, 0))
            s.setblocking(False)
            socks.append(s)
        except OSError:
            s.close()

    if interface_address:
        make(interface_address)
        return socks
    make("0.0.0.0")
    # one socket per interface as well (needs CAP_NET_RAW): reaches cameras on NICs without a route
    for _, name in socket.if_nameindex():
        make("0.0.0.0", name)
    return socks


def gvcp_discover(interface_address: str | None = None, timeout: float = 1.0) -> list[dict]:
    """GigE Vision discovery without opening any device: broadcast DISCOVERY_CMD (from
    ``interface_address``, else on every interface) and parse the acks' bootstrap registers.
    Returns dicts with address, serial, user_id, vendor, model."""
    import select
    import socket

    socks = _discovery_sockets(interface_address)
    found: dict[str, dict] = {}
    # key 0x42, flags: ack required + broadcast ack allowed, DISCOVERY_CMD, length 0, req id 1
    cmd = bytes([0x42, 0x11, 0x00, 0x02, 0x00, 0x00, 0x00, 0x01])
    try:
        live = []
        for s in socks:
            try:
                s.sendto(cmd, ("255.255.255.255", GVCP_PORT))
                live.append(s)
            except OSError:
                pass
        t0 = time.monotonic()
        while live and time.monotonic() - t0 < timeout:
            ready, _, _ = select.select(live, [], [], 0.05)
            for s in ready:
                try:
                    data, _ = s.recvfrom(2048)
                except OSError:
                    continue
                if len(data) < 8 + 0xF8 or data[2:4] != b"\x00\x03":
                    continue
                p = data[8:]

                def text(off, n):
                    return p[off:off + n].split(b"\0")[0].decode(errors="replace")

                addr = socket.inet_ntoa(p[0x24:0x28])
                found[addr] = {"address": addr, "serial": text(0xD8, 16), "user_id": text(0xE8, 16),
                               "vendor": text(0x48, 32), "model": text(0x68, 32)}
    finally:
        for s in socks:
            s.close()
    return list(found.values())


def _new_camera(ident: str):
    Aravis = aravis()
    from gi.repository import GLib
    try:
        return Aravis.Camera.new(ident)
    except GLib.Error as e:
        raise DeviceUnavailable(str(e.message)) from None


def describe(serial=None, user_id=None, address=None) -> str:
    parts = [f"serial {serial}" if serial else "", f"user id {user_id}" if user_id else "",
             f"address {address}" if address else ""]
    return ", ".join(p for p in parts if p)


def open_camera(*, serial: str | None = None, user_id: str | None = None, address: str | None = None,
                timeout: float = 5.0, interface_address: str | None = None):
    """Open a camera and check its identity. ``address`` is tried directly (unicast GVCP, no
    broadcast); otherwise discovery finds the device whose serial or user id matches.
    Returns (Aravis.Camera, DeviceInfo-like dict). Raises DeviceUnavailable when no such device
    answers, DeviceFault when the device at ``address`` has another serial / user id."""
    who = describe(serial, user_id, address)
    t0 = time.monotonic()
    if address:
        try:
            cam = _new_camera(address)
        except DeviceUnavailable as e:
            raise DeviceUnavailable(f"no camera answers at {address}: {e}") from None
        feats = Features(cam.get_device())
        got_serial = feats.get_or("DeviceSerialNumber", "") or feats.get_or("DeviceID", "")
        got_user = feats.get_or("DeviceUserID", "")
        if serial and got_serial != serial:
            raise DeviceFault(f"camera at {address} has serial {got_serial!r}, expected {serial!r}")
        if user_id and got_user != user_id:
            raise DeviceFault(f"camera at {address} has user id {got_user!r}, expected {user_id!r}")
        return cam, {"serial": got_serial, "user_id": got_user, "address": address,
                     "vendor": feats.get_or("DeviceVendorName", ""), "model": feats.get_or("DeviceModelName", "")}
    while True:
        # GigE Vision devices by their discovery acks (nothing is opened), then Aravis' own
        # discovery (also USB3 Vision) for a serial number
        left = max(0.3, min(1.0, timeout - (time.monotonic() - t0)))
        acks = gvcp_discover(interface_address, timeout=left)
        hit = next((d for d in acks if (not serial or d["serial"] == serial)
                    and (not user_id or d["user_id"] == user_id)), None)
        if hit is not None:
            return open_camera(serial=serial, user_id=user_id, address=hit["address"], timeout=timeout)
        devices = [] if user_id else [d for d in discover() if d.serial == serial and d.protocol != "GigEVision"]
        for d in devices:
            try:
                cam = _new_camera(d.id)
            except DeviceUnavailable:
                continue
            return cam, {"serial": d.serial, "user_id": "", "address": d.address, "vendor": d.vendor,
                         "model": d.model}
        if time.monotonic() - t0 + 1.0 > timeout:
            seen = ", ".join(f"{d['serial']}@{d['address']}" for d in acks) or "none"
            raise DeviceUnavailable(f"no camera with {who} found within {timeout:.1f} s (GigE Vision devices seen: {seen})")


class FeatureMissing(DeviceFault):
    """The device has no such GenICam feature (or it is not available now)."""


class Features:
    """Typed GenICam feature access on an Aravis.Device; errors name the feature."""

    def __init__(self, device):
        self.dev = device
        self.Aravis = aravis()

    def has(self, name: str) -> bool:
        try:
            return bool(self.dev.is_feature_available(name))
        except Exception:
            return self.dev.get_feature(name) is not None

    def _node(self, name: str):
        node = self.dev.get_feature(name)
        if node is None:
            raise FeatureMissing(f"device has no feature {name}")
        return node

    def get(self, name: str):
        """Value of a feature as str (enumeration, string), float, int or bool."""
        from gi.repository import GLib
        A = self.Aravis
        node = self._node(name)
        try:
            if isinstance(node, A.GcEnumeration) or isinstance(node, A.GcString):
                return self.dev.get_string_feature_value(name)
            if isinstance(node, A.GcBoolean):
                return bool(self.dev.get_boolean_feature_value(name))
            if isinstance(node, A.GcFloat):
                return float(self.dev.get_float_feature_value(name))
            if isinstance(node, A.GcInteger):
                return int(self.dev.get_integer_feature_value(name))
        except GLib.Error as e:
            raise DeviceUnavailable(f"reading {name}: {e.message}") from None
        raise FeatureMissing(f"feature {name} has an unsupported type {type(node).__name__}")

    def get_or(self, name: str, default=None):
        if not self.has(name):
            return default
        try:
            return self.get(name)
        except FeatureMissing:
            return default

    def set(self, name: str, value) -> None:
        """Write a feature, converting to its type; enumeration values by entry name."""
        from gi.repository import GLib
        A = self.Aravis
        node = self._node(name)
        try:
            if isinstance(node, A.GcEnumeration):
                entries = list(self.dev.dup_available_enumeration_feature_values_as_strings(name) or [])
                if entries and str(value) not in entries:
                    raise DeviceFault(f"{name}: {value!r} is not one of {', '.join(entries)}")
                self.dev.set_string_feature_value(name, str(value))
            elif isinstance(node, A.GcBoolean):
                self.dev.set_boolean_feature_value(name, bool(value))
            elif isinstance(node, A.GcFloat):
                self.dev.set_float_feature_value(name, float(value))
            elif isinstance(node, A.GcInteger):
                self.dev.set_integer_feature_value(name, int(round(float(value))))
            elif isinstance(node, A.GcString):
                self.dev.set_string_feature_value(name, str(value))
            else:
                raise FeatureMissing(f"feature {name} has an unsupported type {type(node).__name__}")
        except GLib.Error as e:
            raise DeviceFault(f"writing {name} = {value!r}: {e.message}") from None

    def execute(self, name: str) -> None:
        from gi.repository import GLib
        self._node(name)
        try:
            self.dev.execute_command(name)
        except GLib.Error as e:
            raise DeviceUnavailable(f"{name}: {e.message}") from None


def buffer_array(data: bytes, pixel_format: int, width: int, height: int) -> np.ndarray:
    """Copy of one image's pixels as H x W (x channels) numpy array in the format's native type."""
    name = pixel_format_name(pixel_format)
    if name.endswith("32f"):
        dtype = np.dtype("<f4")
    elif bits_per_pixel(pixel_format) in (16, 48) or name in ("Mono12",):
        dtype = np.dtype("<u2")
    elif bits_per_pixel(pixel_format) == 8:
        dtype = np.dtype("u1")
    else:
        raise DeviceFault(f"pixel format {name} is not supported")
    ch = 3 if name.startswith("Coord3D_ABC") else 1
    n = width * height * ch
    a = np.frombuffer(data, dtype=dtype, count=n) if len(data) >= n * dtype.itemsize else None
    if a is None:
        raise DeviceUnavailable(f"short buffer: {len(data)} bytes for {width}x{height} {name}")
    a = a.reshape((height, width, ch) if ch > 1 else (height, width))
    return a.astype(dtype.newbyteorder("="), copy=True)


class ControlWatch:
    """Tells whether a device lost its control channel.

    A GigE device's heartbeat thread emits ``control-lost`` from inside Aravis. A Python handler
    on that signal makes PyGObject wrap the device in that thread, and when the wrapper holds the
    last reference (the driver let the device go meanwhile) the device is finalized there: its
    finalizer joins the heartbeat thread from that same thread, and GLib aborts the process. So
    for GigE devices no handler is connected; the heartbeat's own verdict is read with
    ``is_controller()``. Other devices (USB3 Vision) get the signal handler, disconnected by
    ``close()`` before the device is dropped."""

    def __init__(self, dev):
        A = aravis()
        self._dev = dev
        self._gv = isinstance(dev, A.GvDevice)
        self._flag = False
        self._hid = None
        if not self._gv:
            try:
                self._hid = dev.connect("control-lost", self._on_lost)
            except TypeError:
                self._hid = None

    def _on_lost(self, *_):
        self._flag = True

    @property
    def lost(self) -> bool:
        if self._flag:
            return True
        if self._gv and self._dev is not None:
            try:
                self._flag = not self._dev.is_controller()
            except Exception:
                self._flag = True
        return self._flag

    def close(self) -> None:
        """Disconnect the handler and drop the device reference (call before releasing the device)."""
        if self._hid is not None and self._dev is not None:
            try:
                self._dev.disconnect(self._hid)
            except Exception:
                pass
        self._hid = None
        self._dev = None


def release_in_background(*objects) -> None:
    """Drop Aravis objects of a device that stopped answering. Their finalizers wait out GVCP
    timeouts (seconds); run through ctypes in a daemon thread, they do so without holding the GIL.
    The caller must drop its own references right after this call."""
    import ctypes

    gobject = ctypes.CDLL("libgobject-2.0.so.0")
    gobject.g_object_ref.argtypes = [ctypes.c_void_p]
    gobject.g_object_ref.restype = ctypes.c_void_p
    gobject.g_object_unref.argtypes = [ctypes.c_void_p]
    api = ctypes.pythonapi
    api.PyCapsule_GetPointer.restype = ctypes.c_void_p
    api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    ptrs = []
    for o in objects:
        if o is not None and hasattr(o, "__gpointer__"):
            p = api.PyCapsule_GetPointer(o.__gpointer__, None)
            gobject.g_object_ref(p)
            ptrs.append(p)

    def unref():
        # wait until the Python wrappers are gone (GObject.ref_count follows the type pointer),
        # so that the last, slow unref happens here and not in the caller's thread
        for p in ptrs:
            count = ctypes.c_uint.from_address(p + ctypes.sizeof(ctypes.c_void_p))
            t0 = time.monotonic()
            while count.value > 1 and time.monotonic() - t0 < 30:
                time.sleep(0.05)
            gobject.g_object_unref(p)

    threading.Thread(target=unref, name="aravis-release", daemon=True).start()


STREAM_COUNTERS = ("n_completed_buffers", "n_failures", "n_underruns", "n_timeouts", "n_aborted",
                   "n_missing_frames", "n_size_mismatch_errors", "n_received_packets", "n_missing_packets",
                   "n_error_packets", "n_ignored_packets", "n_resend_requests", "n_resent_packets",
                   "n_duplicated_packets", "n_transferred_bytes")


def stream_statistics(stream) -> dict:
    """Aravis stream counters (buffers, packets, resends) as plain ints."""
    out = {}
    if stream is None:
        return out
    try:
        names = [stream.get_info_name(i) for i in range(stream.get_n_infos())]
        for i, n in enumerate(names):
            if n in STREAM_COUNTERS:
                out[n] = int(stream.get_info_uint64(i))
    except Exception:
        try:
            done, failed, under = stream.get_statistics()
            out = {"n_completed_buffers": int(done), "n_failures": int(failed), "n_underruns": int(under)}
        except Exception:
            pass
    return out
