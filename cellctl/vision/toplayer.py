"""A simple top-face box finder for overhead views (fallback when the full detector is absent):
height levels in the base frame, connected planar regions per level, rectangle fit, face-size match."""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class TopFace:
    T: np.ndarray                  # T_base_box (centre of the box, z up, x along the length edge)
    size: tuple[float, float, float]
    score: float
    info: dict = field(default_factory=dict)


def _levels(z: np.ndarray, min_count: int, bin_m: float = 0.005) -> list[float]:
    if z.size == 0:
        return []
    lo, hi = float(z.min()), float(z.max())
    nb = max(1, int(np.ceil((hi - lo) / bin_m)) + 1)
    hist, edges = np.histogram(z, bins=nb, range=(lo, lo + nb * bin_m))
    sm = np.convolve(hist, [1, 1, 1], mode="same")
    levels = []
    for i in range(len(sm) - 1, -1, -1):
        if sm[i] >= min_count and sm[i] >= sm[max(i - 1, 0)] and sm[i] >= sm[min(i + 1, len(sm) - 1)]:
            zc = 0.5 * (edges[i] + edges[i + 1])
            if all(abs(zc - l) > 0.03 for l in levels):
                levels.append(zc)
    return levels


def find_top_faces(depth_m: np.ndarray, intr, T_base_camera: np.ndarray, box_size, *,
                   size_tol: float = 0.03, level_tol: float = 0.012, floor_z: float | None = None) -> list[TopFace]:
    """Boxes whose top face is visible, in the base frame, for a camera looking down."""
    L, W, H = (float(v) for v in box_size)
    h, w = depth_m.shape
    v, u = np.indices((h, w), dtype=np.float32)
    z = np.nan_to_num(depth_m.astype(np.float32))
    valid = z > 0
    pc = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=-1)
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    pb = pc @ R.T.astype(np.float32) + t.astype(np.float32)
    zb = np.where(valid, pb[..., 2], np.nan)
    # pixels per face at the observed range decide the minimum region size
    med_range = float(np.median(z[valid])) if valid.any() else 1.0
    face_px = (L * intr.fx / med_range) * (W * intr.fy / med_range)
    zs = zb[valid]
    if floor_z is not None:
        zs = zs[zs > floor_z + 0.5 * H]
    out: list[TopFace] = []
    for level in _levels(zs, int(0.25 * face_px)):
        mask = (np.abs(zb - level) < level_tol).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < 0.4 * face_px:
                continue
            sel = lab == k
            xy = pb[sel][:, :2].astype(np.float32)
            (cx, cy), (a, b), ang = cv2.minAreaRect(xy)
            yaw = np.deg2rad(ang)
            ex, ey = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
            if a < b:
                a, b, ex, ey = b, a, ey, -ex
            # a region may hold several touching faces: split into a grid of nL x nW faces
            for nl, nw, fl, fw in ((round(a / L), round(b / W), L, W), (round(a / W), round(b / L), W, L)):
                if nl >= 1 and nw >= 1 and abs(a - nl * fl) < size_tol * nl and abs(b - nw * fw) < size_tol * nw:
                    break
            else:
                continue
            zf = float(np.median(zb[sel]))
            for i in range(nl):
                for j in range(nw):
                    c = np.array([cx, cy]) + ex * ((i - (nl - 1) / 2) * a / nl) + ey * ((j - (nw - 1) / 2) * b / nw)
                    x_axis = np.array([*ex, 0.0]) if fl == L else np.array([*ey, 0.0])
                    y_axis = np.cross([0, 0, 1.0], x_axis)
                    T = np.eye(4)
                    T[:3, 0], T[:3, 1], T[:3, 2] = x_axis, y_axis, [0, 0, 1.0]
                    T[:3, 3] = [c[0], c[1], zf - H / 2]
                    fill = float(sel.sum() / (nl * nw) / face_px)
                    err = abs(a / nl - fl) + abs(b / nw - fw)
                    out.append(TopFace(T, (L, W, H), float(np.clip(1 - err / (2 * size_tol), 0, 1) * min(1.0, fill)),
                                       {"level": zf, "split": [nl, nw]}))
    return out
