"""Replay camera: serves the frames of a directory (depth PNG mm / PLY / PCD, intrinsics.json) as a Camera.

It reads exactly what `cellctl capture` writes (layout in cellctl/frameio.py) and the usual export of
a vendor SDK: depth PNGs with an intrinsics JSON, and/or point clouds (PLY, PCD; organized PCD
keeps its grid as depth). Frames are served in name order, looping or not.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from cellctl.drivers.base import ShutdownViaCleanup
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Frame, Intrinsics, depth_to_points
from cellctl.frameio import (FrameIOError, fit_pinhole, read_depth_png, read_extrinsics, read_intrinsics,
                             read_png, scan_directory)

log = logging.getLogger(__name__)


class ReplayCamera(ShutdownViaCleanup):
    """Camera over a directory of recorded frames.

    ``cfg``: cellctl.config.ReplayConfig. ``configure()`` scans the directory and reads the first
    frame (DeviceFault on a missing directory, no frames, missing intrinsics for depth PNGs or an
    unreadable file); ``capture()`` returns the next frame; at the end it wraps around when
    ``loop`` is set, else raises DeviceUnavailable("no more frames"). Frame.meta carries
    ``source`` (file names), ``index``, ``invalid_fraction``, ``too_many_invalid`` and, when the
    directory has extrinsics, ``T_base_camera`` (4x4, metres)."""

    def __init__(self, name: str, cfg):
        self.name, self.cfg = name, cfg
        self.path = Path(cfg.path).expanduser()
        self._frames: list[dict] = []
        self._next = 0
        self._active = False
        self._lock = threading.Lock()
        self._dir_intr: Intrinsics | None = None
        self._T_base_camera: np.ndarray | None = None
        self._served = 0
        self._last_invalid = None
        self._flagged = 0
        self._state = "unconfigured"

    # ------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        try:
            self._frames = scan_directory(self.path)
        except FrameIOError as e:
            raise DeviceFault(f"{self.name}: {e}") from None
        if not self._frames:
            raise DeviceFault(f"{self.name}: {self.path}: no frames (depth PNG, PLY or PCD files) found")
        cfg = self.cfg
        self._dir_intr = None
        if cfg.intrinsics is not None:
            self._dir_intr = Intrinsics.from_json(cfg.intrinsics)
        elif (self.path / cfg.intrinsics_file).exists():
            try:
                self._dir_intr = read_intrinsics(self.path / cfg.intrinsics_file)
            except FrameIOError as e:
                raise DeviceFault(f"{self.name}: {e}") from None
        self._T_base_camera = None
        ext = self.path / cfg.extrinsics_file
        if ext.exists():
            try:
                self._T_base_camera = read_extrinsics(ext, cfg.extrinsics_key)
            except FrameIOError as e:
                raise DeviceFault(f"{self.name}: {e}") from None
        needs = [f["depth"].name for f in self._frames
                 if "depth" in f and "intrinsics" not in f and "cloud" not in f and self._dir_intr is None]
        if needs:
            raise DeviceFault(f"{self.name}: {self.path}: depth PNGs ({needs[0]} ...) need intrinsics: "
                              f"add {cfg.intrinsics_file} or set intrinsics in the config")
        self._load(0)  # fail now on an unreadable first frame
        self._next = 0
        self._state = "configured"

    def activate(self) -> None:
        if self._state == "unconfigured":
            raise DeviceFault(f"{self.name}: activate before configure")
        self._active = True
        self._state = "active"

    def deactivate(self) -> None:
        self._active = False
        if self._state == "active":
            self._state = "configured"

    def cleanup(self) -> None:
        self._active = False
        self._frames = []
        self._state = "unconfigured"

    def status(self) -> dict:
        return {"name": self.name, "type": "replay", "state": self._state, "path": str(self.path),
                "frames": len(self._frames), "next": self._next, "served": self._served, "loop": self.cfg.loop,
                "last_invalid_fraction": self._last_invalid, "frames_flagged_invalid": self._flagged}

    # ------------------------------------------------------------ frames
    def capture(self, *, timeout: float = 5.0) -> Frame:
        """The next frame of the directory (timeout unused: files are at hand)."""
        with self._lock:
            if not self._active:
                raise DeviceFault(f"{self.name}: capture while not active")
            if self._next >= len(self._frames):
                if not self.cfg.loop:
                    raise DeviceUnavailable(f"{self.name}: no more frames in {self.path} "
                                            f"({len(self._frames)} served, loop off)")
                self._next = 0
            i = self._next
            self._next += 1
        frame = self._load(i)
        self._served += 1
        self._last_invalid = frame.meta["invalid_fraction"]
        if frame.meta["too_many_invalid"]:
            self._flagged += 1
        return frame

    def _intrinsics_for(self, parts: dict) -> Intrinsics | None:
        if self.cfg.intrinsics is None and "intrinsics" in parts:
            return read_intrinsics(parts["intrinsics"])
        return self._dir_intr

    def _load(self, i: int) -> Frame:
        parts = self._frames[i]
        try:
            return self._read(parts, i)
        except FrameIOError as e:
            raise DeviceFault(f"{self.name}: {e}") from None
        except Exception as e:  # CloudIOError and OpenCV errors: a bad file, not a retryable state
            raise DeviceFault(f"{self.name}: frame {parts.get('key')!r}: {e}") from None

    def _read(self, parts: dict, i: int) -> Frame:
        from cellctl.vision.io import read_cloud

        intr = self._intrinsics_for(parts)
        depth = points = color = None
        source = [p.name for k, p in parts.items() if k != "key"]
        if "depth" in parts:
            depth = read_depth_png(parts["depth"], self.cfg.depth_scale_m)
            if intr is not None and (intr.width, intr.height) != (depth.shape[1], depth.shape[0]):
                raise FrameIOError(f"{parts['depth']}: {depth.shape[1]}x{depth.shape[0]} does not match the "
                                   f"intrinsics' {intr.width}x{intr.height}")
        if "cloud" in parts:
            cloud = read_cloud(parts["cloud"], units=self.cfg.cloud_units)
            points = cloud.points.astype(np.float32)
            if depth is None and cloud.organized_shape is not None:
                # organized cloud: its grid is the depth image, its pinhole model the intrinsics
                h, w = cloud.organized_shape
                xyz = np.full((h * w, 3), np.nan, np.float32)
                xyz[cloud.grid_index] = points
                xyz = xyz.reshape(h, w, 3)
                depth = np.where(np.isfinite(xyz[..., 2]) & (xyz[..., 2] > 0), xyz[..., 2], 0).astype(np.float32)
                if cloud.colors is not None:
                    rgb = np.zeros((h * w, 3), np.uint8)
                    rgb[cloud.grid_index] = np.round(np.clip(cloud.colors, 0, 1) * 255).astype(np.uint8)
                    color = rgb.reshape(h, w, 3)
                if intr is None:
                    intr = fit_pinhole(xyz)
        if points is None:
            points = depth_to_points(depth, intr)
        pics = {}
        for part in ("intensity", "confidence"):
            if part in parts:
                pics[part] = read_png(parts[part])
        if "color" in parts:
            color = read_png(parts["color"])
        if depth is not None:
            invalid = float(np.count_nonzero(depth <= 0)) / depth.size
        else:
            invalid = 0.0
        meta = {"source": source, "index": i, "key": parts["key"], "invalid_fraction": invalid,
                "too_many_invalid": invalid > self.cfg.max_invalid_fraction}
        if self._T_base_camera is not None:
            meta["T_base_camera"] = self._T_base_camera.copy()
        return Frame(points=np.ascontiguousarray(points, dtype=np.float32), stamp=time.time(), camera_id=self.name,
                     intrinsics=intr, depth=depth, intensity=pics.get("intensity"), color=color,
                     confidence=pics.get("confidence"), meta=meta)
