"""Simulated structured-light 3D camera: GigE Vision on loopback (Aravis GvFakeCamera + sl_camera.xml).

It renders the simulated world (drivers/sim/world.py) from a fixed mount and streams, by PixelFormat:
Coord3D_ABC32f (organized x, y, z in mm, camera frame as OpenCV; invalid pixels all 0), Coord3D_C16
(z as uint16 with Scan3dCoordinateScale/Offset, 0 invalid), Coord3D_C32f (z in mm), Mono8/Mono16
(intensity). Scan3dFocalLength / Scan3dPrincipalPointU/V carry the pinhole model.

Run it on its own:  python -m cellctl.drivers.sim.sl_camera --host 127.0.0.50 --serial SL01
The host must be an address of a local interface (Aravis' fake binds its GVCP socket there); it
prints one JSON line {"ready": true, ...} on stdout once it listens.
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import struct
import sys
import threading
from importlib import resources

import numpy as np

from cellctl.frame import Intrinsics
from cellctl.stopsignal import StopSignal

# PFNC pixel format codes served by sl_camera.xml
PF_COORD3D_ABC32F = 0x026000C0
PF_COORD3D_C16 = 0x011000B8
PF_COORD3D_C32F = 0x012000BF
PF_MONO16 = 0x01100007
PF_MONO8 = 0x01080001

# fake camera registers (Aravis ArvFakeCamera layout) and this camera's Scan3d block
REG_WIDTH, REG_HEIGHT = 0x100, 0x104
REG_SENSOR_HEIGHT, REG_SENSOR_WIDTH = 0x118, 0x11C
REG_EXPOSURE_US = 0x120
REG_PIXEL_FORMAT = 0x128
REG_FRAME_PERIOD_US = 0x138
REG_TRIGGER_MODE = 0x300
REG_SCALE = 0x1010          # + 4 * coordinate (A, B, C), float32 BE
REG_OFFSET = 0x1020
REG_INVALID_VALUE = 0x1030
REG_INVALID_FLAG = 0x1040
REG_DISTANCE_UNIT = 0x1044
REG_COORD_SYSTEM = 0x104C
REG_FOCAL, REG_PPU, REG_PPV = 0x1050, 0x1054, 0x1058
GVBS_VENDOR, GVBS_MODEL, GVBS_USER_ID = 0x48, 0x68, 0xE8
GVBS_TICK_FREQ_LOW = 0x940

_FILL = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_uint32)


def _libs():
    arv = ctypes.CDLL(ctypes.util.find_library("aravis-0.8") or "libaravis-0.8.so.0")
    gobj = ctypes.CDLL(ctypes.util.find_library("gobject-2.0") or "libgobject-2.0.so.0")
    arv.arv_gv_fake_camera_new_full.restype = ctypes.c_void_p
    arv.arv_gv_fake_camera_new_full.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p]
    arv.arv_gv_fake_camera_is_running.argtypes = [ctypes.c_void_p]
    arv.arv_gv_fake_camera_get_fake_camera.restype = ctypes.c_void_p
    arv.arv_gv_fake_camera_get_fake_camera.argtypes = [ctypes.c_void_p]
    arv.arv_fake_camera_write_register.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32]
    arv.arv_fake_camera_write_memory.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_char_p]
    arv.arv_fake_camera_set_fill_pattern.argtypes = [ctypes.c_void_p, _FILL, ctypes.c_void_p]
    arv.arv_buffer_get_data.restype = ctypes.c_void_p
    arv.arv_buffer_get_data.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t)]
    gobj.g_object_unref.argtypes = [ctypes.c_void_p]
    return arv, gobj


def render_scene(world, T_base_camera: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free depth (H x W metres along z, 0 = no hit) and intensity (H x W in [0, 1]) of the world."""
    depth, cos_inc = world.render_depth(np.asarray(T_base_camera, float), intr)
    intensity = np.clip(0.15 + 0.8 * cos_inc, 0.0, 1.0).astype(np.float32)
    intensity[depth == 0] = 0.0
    return depth.astype(np.float32), intensity


class SimSLCamera:
    """A GigE Vision structured-light camera on ``host`` (an address of a local interface).

    ``depth_m`` (the noise-free rendered depth, metres) is the ground truth of every frame when
    ``noise_mm`` is 0 (pixels beyond ``max_depth_m``, when set, are 0 = no measurement). ``c16_scale_mm`` / ``c16_offset_mm`` define Coord3D_C16 raw values:
    z_mm = raw * scale + offset.
    """

    def __init__(self, host: str, serial: str, *, intrinsics: Intrinsics, T_base_camera, world=None,
                 depth_m: np.ndarray | None = None, intensity: np.ndarray | None = None,
                 c16_scale_mm: float = 0.1, c16_offset_mm: float = 0.0, noise_mm: float = 0.0,
                 frame_rate: float = 10.0, seed: int = 1, user_id: str = "", max_depth_m: float = 0.0):
        if len(serial) >= 16 or not serial:
            raise ValueError("serial must have 1..15 characters")
        self.host, self.serial, self.intr = host, serial, intrinsics
        if depth_m is None:
            if world is None:
                raise ValueError("give a world or a depth map")
            depth_m, intensity = render_scene(world, T_base_camera, intrinsics)
        self.depth_m = np.asarray(depth_m, np.float32).copy()
        if max_depth_m > 0:   # beyond the working range there is no measurement
            self.depth_m[self.depth_m > max_depth_m] = 0.0
        if self.depth_m.shape != (intrinsics.height, intrinsics.width):
            raise ValueError("depth map shape does not match the intrinsics")
        self.intensity = (np.asarray(intensity, np.float32) if intensity is not None
                          else np.where(self.depth_m > 0, 0.6, 0.0).astype(np.float32))
        self.c16_scale_mm, self.c16_offset_mm = float(c16_scale_mm), float(c16_offset_mm)
        self.frame_rate, self.user_id = float(frame_rate), user_id
        self._payloads = self._make_payloads(noise_mm, seed)
        self._gv = None
        self._cb = _FILL(self._fill)
        self._lock = threading.Lock()
        self._variant = 0

    # ------------------------------------------------------------ frame data
    def _make_payloads(self, noise_mm: float, seed: int) -> dict[int, list[bytes]]:
        intr, d = self.intr, self.depth_m
        rng = np.random.default_rng(seed)
        variants = 4 if noise_mm > 0 else 1
        v, u = np.indices(d.shape, dtype=np.float32)
        out: dict[int, list[bytes]] = {PF_COORD3D_ABC32F: [], PF_COORD3D_C16: [], PF_COORD3D_C32F: []}
        for _ in range(variants):
            z = d * 1000.0
            if noise_mm > 0:
                z = z + rng.normal(0.0, noise_mm, z.shape).astype(np.float32)
            z = np.where(d > 0, z, 0.0).astype(np.float32)
            xyz = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=-1)
            out[PF_COORD3D_ABC32F].append(xyz.astype("<f4").tobytes())
            out[PF_COORD3D_C32F].append(z.astype("<f4").tobytes())
            raw = np.round((z - self.c16_offset_mm) / self.c16_scale_mm)
            raw = np.where(d > 0, np.clip(raw, 1, 65535), 0).astype("<u2")
            out[PF_COORD3D_C16].append(raw.tobytes())
        out[PF_MONO16] = [np.round(self.intensity * 65535).astype("<u2").tobytes()]
        out[PF_MONO8] = [np.round(self.intensity * 255).astype(np.uint8).tobytes()]
        return out

    def _fill(self, buf, _data, _exposure_us, _gain, pixel_format):
        # runs in the fake camera's streaming thread
        frames = self._payloads.get(pixel_format)
        if not frames or not buf:
            return
        with self._lock:
            payload = frames[self._variant % len(frames)]
            self._variant += 1
        # the fake allocates Width x Height x bits-per-pixel / 8 bytes (what each payload holds);
        # arv_buffer_get_data reports no size for it, so the size is ours
        size = ctypes.c_size_t(0)
        ptr = self._arv.arv_buffer_get_data(buf, ctypes.byref(size))
        if ptr:
            ctypes.memmove(ptr, payload, len(payload))

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "SimSLCamera":
        self._arv, self._gobj = _libs()
        xml = resources.files("cellctl.drivers.sim").joinpath("sl_camera.xml")
        with resources.as_file(xml) as xml_path:
            gv = self._arv.arv_gv_fake_camera_new_full(self.host.encode(), self.serial.encode(), str(xml_path).encode())
        if not gv or not self._arv.arv_gv_fake_camera_is_running(gv):
            if gv:
                self._gobj.g_object_unref(gv)
            raise OSError(f"cannot listen on {self.host}:3956 (address not on a local interface, or in use)")
        self._gv = gv
        fc = self._arv.arv_gv_fake_camera_get_fake_camera(gv)
        w, h = self.intr.width, self.intr.height
        reg = lambda a, v: self._arv.arv_fake_camera_write_register(fc, a, int(v))
        f32 = lambda a, v: reg(a, struct.unpack(">I", struct.pack(">f", float(v)))[0])
        text = lambda a, s, n: self._arv.arv_fake_camera_write_memory(fc, a, n, s.encode().ljust(n, b"\0")[:n])
        text(GVBS_VENDOR, "cellctl", 32)
        text(GVBS_MODEL, "SimSL", 32)
        text(GVBS_USER_ID, self.user_id, 16)
        for a, v in ((REG_SENSOR_WIDTH, w), (REG_SENSOR_HEIGHT, h), (REG_WIDTH, w), (REG_HEIGHT, h),
                     (REG_PIXEL_FORMAT, PF_COORD3D_ABC32F), (REG_TRIGGER_MODE, 0), (REG_EXPOSURE_US, 20000),
                     (REG_FRAME_PERIOD_US, round(1e6 / self.frame_rate)), (REG_INVALID_FLAG, 1),
                     (REG_DISTANCE_UNIT, 0), (REG_COORD_SYSTEM, 0)):
            reg(a, v)
        for i in range(3):
            f32(REG_SCALE + 4 * i, self.c16_scale_mm if i == 2 else 1.0)
            f32(REG_OFFSET + 4 * i, self.c16_offset_mm if i == 2 else 0.0)
        f32(REG_INVALID_VALUE, 0.0)
        f32(REG_FOCAL, self.intr.fx)
        f32(REG_PPU, self.intr.cx)
        f32(REG_PPV, self.intr.cy)
        self._arv.arv_fake_camera_set_fill_pattern(fc, self._cb, None)
        return self

    def close(self) -> None:
        if self._gv:
            self._gobj.g_object_unref(self._gv)
            self._gv = None


def _parse_T(text: str) -> np.ndarray:
    from cellctl.geometry import T_from_json
    return np.asarray(T_from_json(json.loads(text)), float)


def main(argv: list[str] | None = None) -> int:
    """Run one simulated structured-light camera in the foreground until SIGINT/SIGTERM."""
    from cellctl.procs import bind_to_parent
    bind_to_parent()
    from cellctl.config import ConfigError, SimCameraConfig, load_config

    p = argparse.ArgumentParser(prog="sl_camera", description="simulated structured-light camera (GigE Vision)")
    p.add_argument("--host", default="127.0.0.1", help="address of a local interface to listen on")
    p.add_argument("--serial", default="SIMSL01", help="device serial number (1..15 characters)")
    p.add_argument("--user-id", default="", help="DeviceUserID")
    p.add_argument("--config", help="cell config whose sim.world is rendered (embedded sim.yaml by default)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fx", type=float, default=560.0, help="focal length, px (fy = fx)")
    p.add_argument("--cx", type=float, help="principal point, px (image centre by default)")
    p.add_argument("--cy", type=float)
    p.add_argument("--T-base-camera", dest="T_base_camera",
                   help="camera mount as a JSON 4x4 (default: the sim overhead mount)")
    p.add_argument("--c16-scale-mm", type=float, default=0.1, help="Coord3D_C16 mm per raw value")
    p.add_argument("--c16-offset-mm", type=float, default=0.0, help="Coord3D_C16 offset, mm")
    p.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian depth noise sigma, mm")
    p.add_argument("--frame-rate", type=float, default=10.0)
    p.add_argument("--max-depth-m", type=float, default=0.0, help="no measurement beyond this depth (0: no limit)")
    p.add_argument("--truth-out", help="write the noise-free depth (metres, .npy) here")
    a = p.parse_args(argv)
    if not (16 <= a.width <= 4096 and 16 <= a.height <= 4096 and a.fx > 0 and a.c16_scale_mm > 0
            and 0 < a.frame_rate <= 100 and a.noise_mm >= 0):
        print("sl_camera: bad geometry, scale, noise or frame rate", file=sys.stderr)
        return 2
    try:
        cfg = load_config(a.config)
        T = _parse_T(a.T_base_camera) if a.T_base_camera else np.asarray(SimCameraConfig().T_base_camera, float)
    except ConfigError as e:
        print("\n".join(e.messages), file=sys.stderr)
        return 2
    except (ValueError, json.JSONDecodeError) as e:
        print(f"sl_camera: --T-base-camera: {e}", file=sys.stderr)
        return 2
    from cellctl.drivers.sim.world import World

    intr = Intrinsics(a.width, a.height, a.fx, a.fx,
                      a.cx if a.cx is not None else (a.width - 1) / 2, a.cy if a.cy is not None else (a.height - 1) / 2)
    cam = SimSLCamera(a.host, a.serial, intrinsics=intr, T_base_camera=T, world=World.from_config(cfg.sim.world),
                      c16_scale_mm=a.c16_scale_mm, c16_offset_mm=a.c16_offset_mm, noise_mm=a.noise_mm,
                      frame_rate=a.frame_rate, user_id=a.user_id, max_depth_m=a.max_depth_m)
    if a.truth_out:
        np.save(a.truth_out, cam.depth_m)
    try:
        cam.start()
    except OSError as e:
        print(f"sl_camera: {e}", file=sys.stderr)
        return 1
    stop = StopSignal()
    print(json.dumps({"ready": True, "host": a.host, "serial": a.serial, "intrinsics": intr.to_json()}), flush=True)
    while not stop.wait(0.5):
        pass
    cam.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
