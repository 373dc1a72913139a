"""Frame: what every camera driver returns (points in metres, camera frame as OpenCV)."""
from __future__ import annotations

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
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise ValueError(f"intrinsics missing keys: {', '.join(missing)}")
        w, h = int(d["width"]), int(d["height"])
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        if w <= 0 or h <= 0 or fx <= 0 or fy <= 0:
            raise ValueError("intrinsics need positive width, height, fx, fy")
        dist = d.get("dist")
        return cls(w, h, fx, fy, cx, cy, tuple(float(v) for v in dist) if dist is not None else None)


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
