"""Simulated blaze-like ToF camera: GigE Vision on a loopback address through Aravis.GvFakeCamera,
rendering the simulated world's depth, intensity and confidence with a ToF noise model.

Run: ``cellctl sim camera --host 127.0.0.1 --serial SIMBLAZE01 [--world HOST:PORT | --world-file FILE]
[--config CELL.yaml]``; prints ``READY`` on stdout once it serves GVCP on HOST:3956.

Streaming scheme (GvFakeCamera sends one image per GVSP block): the enabled components of one
rendered frame (ComponentSelector/ComponentEnable: Range, Intensity, Confidence) are sent as
consecutive buffers in that order, each with its own pixel format in the leader (Coord3D_C16,
Mono16, Confidence16). With GevSCCFGMultiPartEnable on, they travel instead as the parts of one
multipart block (GVSP 2.x with extended ids, sent by this module itself). With TriggerMode=On /
TriggerSource=Software one TriggerSoftware renders and sends one frame. Range raw values r give millimetres as r * Scan3dCoordinateScale + Scan3dCoordinateOffset;
r == Scan3dInvalidDataValue (0) means no measurement.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np

from cellctl.stopsignal import StopSignal

GVCP_PORT = 3956

# pixel formats (PFNC)
PF_COORD3D_C16 = 0x011000B8
PF_MONO16 = 0x01100007
PF_CONFIDENCE16 = 0x011000C7
COMPONENTS = ("Range", "Intensity", "Confidence")
COMPONENT_PF = (PF_COORD3D_C16, PF_MONO16, PF_CONFIDENCE16)

# registers the ArvFakeCamera core reads itself
REG_WIDTH, REG_HEIGHT = 0x100, 0x104
REG_SENSOR_HEIGHT, REG_SENSOR_WIDTH = 0x118, 0x11C
REG_EXPOSURE_US = 0x120
REG_ACQUISITION = 0x124
REG_LEADER_PIXEL_FORMAT = 0x128
REG_FRAME_PERIOD_US = 0x138
REG_TRIGGER_MODE, REG_TRIGGER_SOURCE, REG_TRIGGER_SOFTWARE = 0x300, 0x304, 0x30C
# GVBS strings
REG_VENDOR, REG_MODEL, REG_MANUFACTURER_INFO, REG_USER_ID = 0x48, 0x68, 0xA8, 0xE8
# the simulator's block (see blaze_sim.xml)
REG_COMPONENT_ENABLE = 0x4000      # + 4 * component
REG_PIXEL_FORMAT = 0x4010          # + 4 * component
REG_COMPONENT_ID = 0x4024          # + 4 * component
REG_OPERATING_MODE = 0x4030
REG_CONFIDENCE_THRESHOLD = 0x4034
REG_DEPTH_MIN, REG_DEPTH_MAX = 0x4038, 0x403C
REG_FRAME_RATE = 0x4040            # double
REG_EXPOSURE = 0x4048              # double, us
REG_C16_OFFSET = 0x4058            # double, mm
REG_INVALID_VALUE = 0x4060         # double
REG_FOCAL_LENGTH, REG_PP_U, REG_PP_V = 0x4068, 0x4070, 0x4078
REG_INVALID_FLAG = 0x4080
REG_TRIGGER_REQUEST = 0x4090       # TriggerSoftware as written by clients
REG_ACQUISITION_COMMAND = 0x4094   # AcquisitionStart/Stop as written by clients
REG_MULTIPART = 0x4098             # GevSCCFGMultiPartEnable
# GVBS
REG_CCP = 0x0A00
REG_SCP_PORT, REG_SCPS_PACKET_SIZE, REG_SCDA = 0x0D00, 0x0D04, 0x0D18
# GVSP multipart data types per component: 3D image, 2D image, confidence map
MULTIPART_DATA_TYPE = (0x0005, 0x0001, 0x0009)

# mm per C16 unit for OperatingMode ShortRange (0) / LongRange (1); the XML's
# Scan3dCoordinateScale formula gives the same numbers
C16_SCALE_MM = {0: 0.125, 1: 0.25}


def genicam_xml_path() -> str:
    """Path of the shipped GenICam description (drivers/sim/blaze_sim.xml)."""
    return str(resources.files("cellctl.drivers.sim").joinpath("blaze_sim.xml"))


def _log(msg: str) -> None:
    print(f"tof_camera: {msg}", file=sys.stderr, flush=True)


def address_assigned(host: str) -> bool:
    """True if ``host`` can be bound (it is an address of a local interface)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        return True
    except OSError:
        return False
    finally:
        s.close()


def interface_has_address(host: str) -> bool:
    """True if some interface lists ``host`` (Aravis looks the interface up by address)."""
    try:
        out = subprocess.run(["ip", "-o", "-4", "addr", "show"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return True
    return any(f" {host}/" in line for line in out.splitlines())


def gvcp_port_free(host: str) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, GVCP_PORT))
        return True
    except OSError:
        return False
    finally:
        s.close()


class _Aravis:
    """The few libaravis C entry points the fake needs beyond GI (fill callback, raw memory)."""

    FILL = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_uint32)

    def __init__(self):
        lib = ctypes.CDLL("libaravis-0.8.so.0")
        lib.arv_buffer_get_data.restype = ctypes.c_void_p
        lib.arv_buffer_get_data.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t)]
        lib.arv_fake_camera_set_fill_pattern.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        lib.arv_fake_camera_set_fill_pattern.restype = None
        lib.arv_fake_camera_write_memory.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_char_p]
        lib.arv_fake_camera_write_memory.restype = ctypes.c_int
        lib.arv_fake_camera_read_memory.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_void_p]
        lib.arv_fake_camera_read_memory.restype = ctypes.c_int
        self.lib = lib
        api = ctypes.pythonapi
        api.PyCapsule_GetPointer.restype = ctypes.c_void_p
        api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
        self._capsule_ptr = api.PyCapsule_GetPointer

    def pointer(self, gobject) -> int:
        return self._capsule_ptr(gobject.__gpointer__, None)


class WorldSource:
    """Where each frame's world comes from: a fixed World, or the fake robot's world server."""

    def __init__(self, world=None, server: tuple[str, int] | None = None):
        self._world = world
        self._server = server
        self._client = None
        self._last = None
        self._last_error_log = 0.0

    def get(self):
        """(World, T_base_tool 4x4)."""
        from cellctl.drivers.sim.world import World, WorldClient

        if self._server is None:
            return self._world, self._world._T_base_tool
        try:
            if self._client is None:
                self._client = WorldClient(*self._server, timeout=2.0)
            s = self._client.snapshot()
            self._last = (World.from_snapshot(s), np.asarray(s.get("T_base_tool", np.eye(4)), dtype=float))
        except (OSError, ValueError, RuntimeError) as e:
            if self._client is not None:
                self._client.close()
            self._client = None
            if time.monotonic() - self._last_error_log > 5:
                _log(f"world server {self._server[0]}:{self._server[1]} unavailable ({e}); keeping the last world")
                self._last_error_log = time.monotonic()
        if self._last is None:
            raise RuntimeError("no world yet")
        return self._last


class ToFCameraSim:
    """One simulated camera: a GvFakeCamera with the blaze-like GenICam description, whose buffers
    are filled from renderings of the world (ToFRenderer + ToFNoise)."""

    def __init__(self, host: str, serial: str, *, intr, T_base_camera, world: WorldSource,
                 T_tool_camera=None, noise=None, user_id: str = "", xml: str | None = None,
                 lost_packet_ratio: float = 0.0, frame_rate: float = 10.0, c16_offset_mm: float = 0.0,
                 confidence_threshold: int = 300):
        from cellctl.drivers.sim.tof_noise import ToFNoise
        from cellctl.drivers.sim.tof_render import ToFRenderer

        self.host, self.serial = host, serial
        self.intr = intr
        self.T_base_camera = np.asarray(T_base_camera, dtype=float)
        self.T_tool_camera = None if T_tool_camera is None else np.asarray(T_tool_camera, dtype=float)
        self.world = world
        self.noise = noise or ToFNoise(enabled=False)
        self.renderer = ToFRenderer(intr)
        self.user_id = user_id
        self.xml = xml or genicam_xml_path()
        self.lost_packet_ratio = lost_packet_ratio
        self.frame_rate = frame_rate
        self.c16_offset_mm = c16_offset_mm
        self.confidence_threshold = confidence_threshold
        self._gv = None
        self._ptr = None
        self._group: dict[int, bytes] | None = None
        self._lock = threading.Lock()
        self._frames = threading.Condition()
        self._render_lock = threading.Lock()
        self._latest: tuple[int, dict[int, bytes]] | None = None    # (sequence, group) from the poll loop
        self._pending: dict[int, bytes] | None = None                # rendered for a software trigger
        self._seq = 0
        self._used_seq = -1
        self._last_render = 0.0
        self._last_sync = 0.0
        self._mp_socket = None
        self._mp_frame_id = 0
        self._rng = np.random.default_rng()
        self.frames_rendered = 0
        self.buffers_sent = 0
        self.render_seconds = 0.0

    # ------------------------------------------------------------ registers
    def _w32(self, addr: int, value: int) -> None:
        self._fake.write_register(addr, int(value) & 0xFFFFFFFF)

    def _r32(self, addr: int) -> int:
        return int(self._fake.read_register(addr)[1])

    def _wdouble(self, addr: int, value: float) -> None:
        self._arv.lib.arv_fake_camera_write_memory(self._ptr, addr, 8, struct.pack(">d", float(value)))

    def _rdouble(self, addr: int) -> float:
        buf = ctypes.create_string_buffer(8)
        self._arv.lib.arv_fake_camera_read_memory(self._ptr, addr, 8, buf)
        return struct.unpack(">d", buf.raw)[0]

    def _wstring(self, addr: int, size: int, text: str) -> None:
        data = text.encode()[: size - 1].ljust(size, b"\0")
        self._arv.lib.arv_fake_camera_write_memory(self._ptr, addr, size, data)

    # ------------------------------------------------------------ life
    def start(self) -> None:
        """Bind GVCP on host:3956 and serve. Raises RuntimeError with the reason when it cannot."""
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis

        if not address_assigned(self.host) or not interface_has_address(self.host):
            raise RuntimeError(f"address {self.host} is not assigned to a local interface; add it with "
                               f"'ip addr add {self.host}/32 dev lo' (root) or use a network namespace")
        if not gvcp_port_free(self.host):
            raise RuntimeError(f"{self.host}:{GVCP_PORT} is in use (another GigE Vision camera there?)")
        self._arv = _Aravis()
        gv = Aravis.GvFakeCamera.new_full(self.host, self.serial, self.xml)
        if self.lost_packet_ratio > 0:
            gv.set_property("gvsp-lost-ratio", float(self.lost_packet_ratio))
        if not gv.is_running():
            raise RuntimeError(f"GvFakeCamera could not start on {self.host}")
        self._gv = gv
        self._fake = gv.get_fake_camera()
        self._ptr = self._arv.pointer(self._fake)
        self._init_registers()
        self._cb = _Aravis.FILL(self._fill)          # keep a reference: C holds the pointer
        self._arv.lib.arv_fake_camera_set_fill_pattern(self._ptr, ctypes.cast(self._cb, ctypes.c_void_p), None)
        self._fake.set_trigger_frequency(100.0)       # software-trigger polling rate
        self._mp_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._mp_socket.bind((self.host, 0))

    def _init_registers(self) -> None:
        w, h = self.intr.width, self.intr.height
        self._wstring(REG_VENDOR, 32, "cellctl")
        self._wstring(REG_MODEL, 32, "blaze-sim")
        self._wstring(REG_MANUFACTURER_INFO, 48, "simulated ToF camera (cellctl)")
        self._wstring(REG_USER_ID, 16, self.user_id)
        for a, v in ((REG_SENSOR_WIDTH, w), (REG_SENSOR_HEIGHT, h), (REG_WIDTH, w), (REG_HEIGHT, h),
                     (REG_LEADER_PIXEL_FORMAT, PF_COORD3D_C16), (REG_OPERATING_MODE, 0),
                     (REG_CONFIDENCE_THRESHOLD, self.confidence_threshold), (REG_DEPTH_MIN, 0),
                     (REG_DEPTH_MAX, 10000), (REG_INVALID_FLAG, 1), (REG_TRIGGER_MODE, 0),
                     (REG_TRIGGER_SOURCE, 1), (REG_EXPOSURE_US, 1000), (REG_TRIGGER_REQUEST, 0),
                     (REG_ACQUISITION_COMMAND, 0), (REG_MULTIPART, 0), (REG_ACQUISITION, 0)):
            self._w32(a, v)
        for i, pf in enumerate(COMPONENT_PF):
            self._w32(REG_COMPONENT_ENABLE + 4 * i, 1 if i == 0 else 0)
            self._w32(REG_PIXEL_FORMAT + 4 * i, pf)
            self._w32(REG_COMPONENT_ID + 4 * i, i)
        self._wdouble(REG_FRAME_RATE, self.frame_rate)
        self._wdouble(REG_EXPOSURE, 1000.0)
        self._wdouble(REG_C16_OFFSET, self.c16_offset_mm)
        self._wdouble(REG_INVALID_VALUE, 0.0)
        self._wdouble(REG_FOCAL_LENGTH, self.intr.fx)
        self._wdouble(REG_PP_U, self.intr.cx)
        self._wdouble(REG_PP_V, self.intr.cy)
        self.sync_registers()

    def enabled_components(self) -> list[int]:
        return [i for i in range(3) if self._r32(REG_COMPONENT_ENABLE + 4 * i)]

    def sync_registers(self) -> None:
        """Derived registers: the per-buffer period from AcquisitionFrameRate and the enabled count."""
        rate = self._rdouble(REG_FRAME_RATE)
        rate = rate if np.isfinite(rate) and rate > 0 else self.frame_rate
        n = max(1, len(self.enabled_components()))
        self._w32(REG_FRAME_PERIOD_US, max(1000, int(1e6 / (rate * n))))

    def stop(self) -> None:
        self._gv = None

    # ------------------------------------------------------------ rendering
    def camera_pose(self, T_base_tool) -> np.ndarray:
        if self.T_tool_camera is not None:
            return np.asarray(T_base_tool, dtype=float) @ self.T_tool_camera
        return self.T_base_camera

    def render_group(self) -> dict[int, bytes]:
        """Render one frame with the current device settings -> raw bytes per component."""
        with self._render_lock:
            return self._render_group()

    def _render_group(self) -> dict[int, bytes]:
        t0 = time.perf_counter()
        world, T_base_tool = self.world.get()
        r = self.renderer.render(world, self.camera_pose(T_base_tool), T_base_tool)
        mode = self._r32(REG_OPERATING_MODE)
        img = self.noise.apply(r.depth, r.cos_inc, r.albedo, exposure_us=self._rdouble(REG_EXPOSURE),
                               long_range=mode == 1)
        scale = C16_SCALE_MM.get(mode, 0.125)
        offset = self._rdouble(REG_C16_OFFSET)
        z_mm = img.depth.astype(np.float64) * 1000.0
        dmin, dmax = self._r32(REG_DEPTH_MIN), self._r32(REG_DEPTH_MAX)
        thr = self._r32(REG_CONFIDENCE_THRESHOLD)
        ok = (img.depth > 0) & (z_mm >= dmin) & (z_mm <= dmax) & (img.confidence >= thr)
        raw = np.round((z_mm - offset) / scale)
        ok &= (raw >= 1) & (raw <= 65535)
        c16 = np.where(ok, raw, 0).astype("<u2")
        self.frames_rendered += 1
        self.render_seconds += time.perf_counter() - t0
        return {0: c16.tobytes(), 1: img.intensity.astype("<u2").tobytes(), 2: img.confidence.astype("<u2").tobytes()}

    def poll(self) -> None:
        """One step of the main loop (call every ~10 ms): start/stop streaming, serve software-trigger
        requests and keep a fresh frame while free-running. Rendering happens here, not in the
        GVCP thread, so the camera keeps answering control requests while it renders."""
        now = time.monotonic()
        if now - self._last_sync > 0.1:
            self.sync_registers()
            self._last_sync = now
        controlled = self._r32(REG_CCP) != 0
        if not controlled and self._r32(REG_ACQUISITION_COMMAND):
            self._w32(REG_ACQUISITION_COMMAND, 0)            # the controller left: acquisition stops
        streaming = controlled and self._r32(REG_ACQUISITION_COMMAND) == 1
        multipart = self._r32(REG_MULTIPART) == 1
        core = 1 if streaming and not multipart else 0
        if self._r32(REG_ACQUISITION) != core:
            self._w32(REG_ACQUISITION, core)
        triggered_mode = self._r32(REG_TRIGGER_MODE) == 1
        if self._r32(REG_TRIGGER_REQUEST):
            self._w32(REG_TRIGGER_REQUEST, 0)
            if triggered_mode and streaming:
                group = self._render_or_none()
                if group is not None and multipart:
                    self.send_multipart(group)
                elif group is not None:
                    with self._lock:
                        self._pending = group
                    self._w32(REG_TRIGGER_SOFTWARE, 1)
            return
        if not triggered_mode and streaming:
            rate = self._rdouble(REG_FRAME_RATE)
            period = 1.0 / rate if np.isfinite(rate) and rate > 0 else 0.1
            if now - self._last_render >= period:
                self._last_render = now
                group = self._render_or_none()
                if group is not None and multipart:
                    self.send_multipart(group)
                elif group is not None:
                    with self._frames:
                        self._seq += 1
                        self._latest = (self._seq, group)
                        self._frames.notify_all()

    def send_multipart(self, group: dict[int, bytes]) -> None:
        """Send the enabled components as one GVSP multipart block (extended ids) to the stream
        channel's destination."""
        dest = (socket.inet_ntoa(struct.pack(">I", self._r32(REG_SCDA))), self._r32(REG_SCP_PORT) & 0xFFFF)
        if dest[1] == 0:
            return
        packet_size = (self._r32(REG_SCPS_PACKET_SIZE) & 0xFFFF) or 1400
        chunk = max(64, packet_size - 20 - 8 - 20 - 8)    # IP, UDP, extended GVSP header, part header
        comps = self.enabled_components() or [0]
        w, h = self.intr.width, self.intr.height
        self._mp_frame_id += 1
        fid = self._mp_frame_id

        def header(content_type: int, packet_id: int, low: int = 0) -> bytes:
            return struct.pack(">HHIQI", 0, 0, 0x80000000 | (content_type << 24) | low, fid, packet_id)

        ts = time.time_ns()
        leader = struct.pack(">HHII", 0, 0x000A, ts >> 32, ts & 0xFFFFFFFF)
        for c in comps:
            n = len(group[c])
            leader += struct.pack(">HHIIHBBIHHIIIIHHI", MULTIPART_DATA_TYPE[c], n >> 32, n & 0xFFFFFFFF,
                                  self._r32(REG_PIXEL_FORMAT + 4 * c), 0, 0, 0, 0, 0, 0, w, h, 0, 0, 0, 0, 0)
        packets = [header(1, 0, len(comps)) + leader]
        pid, base = 1, 0
        for k, c in enumerate(comps):
            data = group[c]
            for off in range(0, len(data), chunk):
                packets.append(header(7, pid) + struct.pack(">BBHI", k, 0, (base + off) >> 32, (base + off) & 0xFFFFFFFF)
                               + data[off:off + chunk])
                pid += 1
            base += len(data)
        packets.append(header(2, pid) + struct.pack(">II", 0x000A, 0))
        for pkt in packets:
            if self.lost_packet_ratio > 0 and self._rng.random() < self.lost_packet_ratio:
                continue
            try:
                self._mp_socket.sendto(pkt, dest)
            except OSError as e:
                _log(f"multipart send to {dest[0]}:{dest[1]} failed: {e}")
                return
        self.buffers_sent += 1

    def _render_or_none(self):
        try:
            return self.render_group()
        except Exception as e:
            _log(f"render failed: {type(e).__name__}: {e}")
            return None

    def _next_group(self) -> dict[int, bytes]:
        """The group for the buffers about to be sent (called in the GVCP thread)."""
        with self._lock:
            if self._pending is not None:
                g, self._pending = self._pending, None
                return g
        with self._frames:
            # free run: wait briefly for a frame newer than the last one sent
            self._frames.wait_for(lambda: self._latest is not None and self._latest[0] != self._used_seq, 0.5)
            if self._latest is not None:
                self._used_seq = self._latest[0]
                return self._latest[1]
        return self.render_group()

    def _fill(self, buf, _data, _exposure, _gain, pixel_format) -> None:
        size = self.intr.width * self.intr.height * ((pixel_format >> 16) & 0xFF) // 8
        ptr = self._arv.lib.arv_buffer_get_data(buf, None)
        try:
            comp = COMPONENT_PF.index(pixel_format) if pixel_format in COMPONENT_PF else None
            enabled = self.enabled_components() or [0]
            if comp is None:
                ctypes.memset(ptr, 0, size)
                comp = enabled[0]
            else:
                if self._group is None or comp == enabled[0] or comp not in enabled:
                    self._group = self._next_group()
                data = self._group[comp]
                ctypes.memmove(ptr, data, min(size, len(data)))
            self.buffers_sent += 1
            pos = enabled.index(comp) if comp in enabled else len(enabled) - 1
            nxt = enabled[(pos + 1) % len(enabled)]
            self._w32(REG_LEADER_PIXEL_FORMAT, COMPONENT_PF[nxt])
            # software trigger: the rest of the group follows the triggered first buffer
            if pos + 1 < len(enabled) and self._r32(REG_TRIGGER_MODE) == 1:
                self._w32(REG_TRIGGER_SOFTWARE, 1)
        except Exception as e:  # never let an exception cross into the C thread; send "no data"
            ctypes.memset(ptr, 0, size)
            _log(f"fill failed: {type(e).__name__}: {e}")


# ---------------------------------------------------------------- command line
def _parse_world(args, cfg):
    from cellctl.drivers.sim.world import World

    spec = args.world_file or args.world
    if spec and (args.world_file or Path(spec).exists()):
        p = Path(spec)
        if not p.exists():
            raise ValueError(f"world file not found: {p}")
        text = p.read_text()
        if p.suffix == ".json":
            return WorldSource(World.from_snapshot(json.loads(text)))
        import yaml
        from cellctl.config import SimWorldConfig, parse_config
        data = yaml.safe_load(text) or {}
        if "sim" in data or "cameras" in data or "cell" in data:
            return WorldSource(World.from_config(parse_config(text, str(p)).sim.world))
        return WorldSource(World.from_config(SimWorldConfig.model_validate(data)))
    if spec:
        host, _, port = spec.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--world: expected HOST:PORT or an existing file, got {spec!r}")
        return WorldSource(server=(host, int(port)))
    return WorldSource(World.from_config(cfg.sim.world))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cellctl sim camera",
                                description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--host", help="address to serve GVCP on (default: config sim.camera.host)")
    p.add_argument("--serial", help="device serial number (default: config sim.camera.serial)")
    p.add_argument("--user-id", default="", help="DeviceUserID (user-defined name), up to 15 characters")
    p.add_argument("--world", help="HOST:PORT of the fake robot's world server, or a world file")
    p.add_argument("--world-file", help="world file: JSON snapshot, a cell config, or a sim.world YAML mapping")
    p.add_argument("--config", help="cell config YAML (embedded sim.yaml by default)")
    p.add_argument("--noise", dest="noise", action="store_true", default=None, help="force the ToF noise model on")
    p.add_argument("--no-noise", dest="noise", action="store_false", help="exact depth")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--frame-rate", type=float, default=10.0, help="default AcquisitionFrameRate, Hz")
    p.add_argument("--confidence-threshold", type=int, default=300, help="default ConfidenceThreshold")
    p.add_argument("--c16-offset-mm", type=float, default=0.0, help="Scan3dCoordinateOffset, mm")
    p.add_argument("--lost-packet-ratio", type=float, default=0.0, help="drop this fraction of GVSP packets")
    p.add_argument("--assign-address", action="store_true",
                   help="add --host to the loopback interface first if missing (needs root)")
    return p


def main(argv=None) -> int:
    from cellctl.procs import bind_to_parent
    bind_to_parent()
    args = build_parser().parse_args(argv)
    from cellctl.config import ConfigError, load_config
    from cellctl.drivers.sim.tof_noise import ToFNoise
    from cellctl.frame import Intrinsics

    try:
        cfg = load_config(args.config)
        world = _parse_world(args, cfg)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"tof_camera: {e}", file=sys.stderr)
        return 2
    sc = cfg.sim.camera
    host = args.host or sc.host
    serial = args.serial or sc.serial
    if not (0 < len(serial) < 16) or len(args.user_id) > 15:
        print("tof_camera: serial must be 1..15 characters, user id up to 15", file=sys.stderr)
        return 2
    if not 0 <= args.lost_packet_ratio < 1:
        print("tof_camera: --lost-packet-ratio must be in [0, 1)", file=sys.stderr)
        return 2
    if args.assign_address and not interface_has_address(host):
        r = subprocess.run(["ip", "addr", "add", f"{host}/32", "dev", "lo"], capture_output=True, text=True)
        if r.returncode != 0:
            print(f"tof_camera: cannot add {host} to lo: {r.stderr.strip()}", file=sys.stderr)
            return 2
    intr = Intrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy)
    noise_on = sc.noise if args.noise is None else args.noise
    sim = ToFCameraSim(host, serial, intr=intr, T_base_camera=np.asarray(sc.T_base_camera),
                       T_tool_camera=None if sc.T_tool_camera is None else np.asarray(sc.T_tool_camera),
                       world=world, noise=ToFNoise(seed=args.seed, enabled=noise_on), user_id=args.user_id,
                       lost_packet_ratio=args.lost_packet_ratio, frame_rate=args.frame_rate,
                       c16_offset_mm=args.c16_offset_mm, confidence_threshold=args.confidence_threshold)
    try:
        world.get()
    except RuntimeError as e:
        _log(f"world not available yet: {e}")
    try:
        sim.start()
    except (RuntimeError, OSError, ImportError, ValueError) as e:
        print(f"tof_camera: {e}", file=sys.stderr)
        return 2
    try:
        sim.render_group()           # warm up: imports, ray-casting scene
    except RuntimeError as e:
        _log(f"first render failed: {e}")
    stop = StopSignal()
    _log(f"serving {serial} on {host}:{GVCP_PORT} ({intr.width}x{intr.height}, noise {'on' if noise_on else 'off'})")
    print("READY", flush=True)
    while not stop.wait(0.01):
        sim.poll()
    _log(f"stopped after {sim.frames_rendered} frames"
         + (f", {1000 * sim.render_seconds / sim.frames_rendered:.0f} ms/frame" if sim.frames_rendered else ""))
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
