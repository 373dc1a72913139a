"""Frame: what every camera driver returns (points in metres, camera frame as OpenCV)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``dist`` = [k1, k2, p1, p2, k3] or None."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] | None = None

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_json(self) -> dict:
        d = {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
             "cx": self.cx, "cy": self.cy}
        if self.dist is not None:
            d["dist"] = list(self.dist)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Intrinsics":
        """From {"width","height","fx","fy","cx","cy"[,"dist"]}, strictly (ValueError): width and
        height whole positive numbers (not booleans), fx, fy > 0, all values finite, the principal
        point within one image size of the image, ``dist`` 4, 5, 8, 12 or 14 finite numbers (an
        empty list means none)."""
        if not isinstance(d, dict):
            raise ValueError("intrinsics: expected a JSON object")
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise ValueError(f"intrinsics missing keys: {', '.join(missing)}")
        for k in ("width", "height"):
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v):
                raise ValueError(f"{k} must be a whole number of pixels, got {v!r}")
        for k in ("fx", "fy", "cx", "cy"):
            if isinstance(d[k], bool):
                raise ValueError(f"{k} must be a number, got {d[k]!r}")
        dist = d.get("dist")
        if dist is not None and not isinstance(dist, (list, tuple)):
            raise ValueError(f"dist must be a list of numbers, got {dist!r}")
        w, h = int(d["width"]), int(d["height"])
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        intr = cls(w, h, fx, fy, cx, cy, tuple(float(v) for v in dist) if dist is not None else None)
        intr.check()
        return intr

    def check(self) -> "Intrinsics":
        """ValueError for intrinsics no pinhole camera has: non-finite values, width, height, fx or
        fy not positive, a principal point farther than one image size outside the image, distortion
        that is not 4, 5, 8, 12 or 14 finite numbers (an empty list means none)."""
        vals = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        bad = [k for k, v in vals.items() if not math.isfinite(v)]
        if bad:
            raise ValueError(f"{', '.join(bad)} must be finite numbers")
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError("intrinsics need positive width, height, fx, fy")
        if not (-self.width <= self.cx <= 2 * self.width and -self.height <= self.cy <= 2 * self.height):
            raise ValueError(f"principal point ({self.cx:g}, {self.cy:g}) is far outside the "
                             f"{self.width}x{self.height} image")
        if self.dist is not None:
            d = self.dist
            if len(d) not in (0, 4, 5, 8, 12, 14) or not all(math.isfinite(v) for v in d):
                raise ValueError(f"dist must be 4, 5, 8, 12 or 14 finite numbers, got {list(d)}")
        return self


def depth_to_points(depth_m: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Organized depth (H x W metres along z, 0/NaN invalid) -> N x 3 float32 valid points."""
    h, w = depth_m.shape
    v, u = np.indices((h, w), dtype=np.float32)
    z = depth_m.astype(np.float32)
    ok = np.isfinite(z) & (z > 0)
    x = (u[ok] - intr.cx) * z[ok] / intr.fx
    y = (v[ok] - intr.cy) * z[ok] / intr.fy
    return np.stack([x, y, z[ok]], axis=1).astype(np.float32)


@dataclass
class Frame:
    """One capture. ``points``: N x 3 float32 metres in the camera frame (valid points only).
    ``depth``: optional organized H x W float32 metres along z (0 = invalid)."""

    points: np.ndarray
    stamp: float
    camera_id: str
    intrinsics: Intrinsics | None = None
    depth: np.ndarray | None = None
    intensity: np.ndarray | None = None
    color: np.ndarray | None = None
    confidence: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
