"""Minimal-volume oriented bounding boxes of point clouds (object measurement, metres).

Candidates: the PCA box, Open3D's hull-edge minimal box (and the exact Jylanki search of its
tensor API when present), and rotating calipers: for every convex-hull face direction the points
are projected onto that face's plane and the minimum-area rectangle of the 2D hull closes the box.
The smallest candidate that contains every point wins; the PCA box is reported alongside.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

log = logging.getLogger(__name__)


@dataclass
class OrientedBox:
    """Box with ``centre`` (metres), ``axes`` (3 x 3, columns = unit edge directions, right-handed)
    and ``dimensions`` (edge lengths along those columns, longest first)."""

    centre: np.ndarray
    axes: np.ndarray
    dimensions: np.ndarray
    method: str = ""

    @property
    def volume(self) -> float:
        return float(np.prod(self.dimensions))

    def T_cloud_box(self) -> np.ndarray:
        """Box frame -> cloud frame (4 x 4)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.axes, self.centre
        return T

    def corners(self) -> np.ndarray:
        """The 8 corners (8 x 3 metres)."""
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
        return self.centre + (s * self.dimensions / 2) @ self.axes.T

    def to_json(self) -> dict:
        return {"centre": self.centre.round(9).tolist(), "dimensions": self.dimensions.round(9).tolist(),
                "axes": self.axes.round(9).tolist(), "volume": round(self.volume, 12), "method": self.method}


def _box_from_frame(P: np.ndarray, R: np.ndarray, method: str) -> OrientedBox:
    """Tightest box of P with edges along the columns of R (re-orthonormalised)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    R = U @ Vt
    q = P @ R
    lo, hi = q.min(0), q.max(0)
    dims = hi - lo
    centre = R @ ((lo + hi) / 2)
    order = np.argsort(-dims, kind="stable")
    A = R[:, order]
    if np.linalg.det(A) < 0:
        A[:, 2] *= -1
    return OrientedBox(centre, A, dims[order], method)


def pca_box(points: np.ndarray) -> OrientedBox:
    """Box along the principal axes of the points."""
    P = np.asarray(points, dtype=np.float64)
    _, _, Vt = np.linalg.svd(P - P.mean(0), full_matrices=False)
    return _box_from_frame(P, Vt.T, "pca")


def _min_rect_2d(Q: np.ndarray):
    """Rotating calipers over the 2D hull edges: (angle, area) of the minimum-area rectangle."""
    try:
        h = Q[ConvexHull(Q).vertices]
    except Exception:
        return 0.0, np.inf
    e = np.roll(h, -1, axis=0) - h
    ang = np.unique(np.mod(np.arctan2(e[:, 1], e[:, 0]), np.pi / 2))
    c, s = np.cos(ang), np.sin(ang)
    u = h @ np.stack([c, s])           # H x A
    v = h @ np.stack([-s, c])
    area = (u.max(0) - u.min(0)) * (v.max(0) - v.min(0))
    j = int(np.argmin(area))
    return float(ang[j]), float(area[j])


def caliper_box(points: np.ndarray, max_faces: int = 400, hull=None) -> OrientedBox:
    """Smallest box having one face parallel to a convex-hull face (rotating calipers per face).
    ``hull``: the points' scipy ConvexHull when the caller has it already."""
    P = np.asarray(points, dtype=np.float64)
    hull = ConvexHull(P) if hull is None else hull
    H = P[hull.vertices]
    normals = hull.equations[:, :3]
    # unique face directions, the largest faces first when there are many
    nz = normals * np.sign(normals[:, [np.argmax(np.abs(normals).sum(0))]] + 1e-12)
    dirs = np.unique(np.round(nz, 4), axis=0)
    if len(dirs) > max_faces:
        dirs = dirs[np.random.default_rng(0).choice(len(dirs), max_faces, replace=False)]
    best, best_vol = None, np.inf
    for n in dirs:
        n = n / np.linalg.norm(n)
        a = np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        Q = np.c_[H @ a, H @ b]
        ang, area = _min_rect_2d(Q)
        hgt = np.ptp(H @ n)
        vol = area * hgt
        if vol < best_vol:
            c, s = np.cos(ang), np.sin(ang)
            u, w = c * a + s * b, -s * a + c * b
            best_vol, best = vol, np.stack([u, w, n], axis=1)
    return _box_from_frame(P, best, "calipers")


_HULL_CAP = 500


def minimal_box(points: np.ndarray, *, tolerance: float = 1e-6) -> tuple[OrientedBox, OrientedBox]:
    """Minimal-volume oriented box of N x 3 points (metres) and the PCA box for comparison.

    Returns (best, pca). Every candidate is verified to contain all points (within ``tolerance``
    metres); raises ValueError for fewer than 4 points or a degenerate (flat) cloud."""
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    if len(P) < 4:
        raise ValueError(f"need at least 4 finite points, got {len(P)}")
    pca = pca_box(P)
    cands = [pca]
    hull = None
    try:
        hull = ConvexHull(P)
        cands.append(caliper_box(P, hull=hull))
    except Exception as e:  # flat or collinear clouds have no 3D hull
        log.info("calipers box failed: %s", e)
    # Open3D's minimal boxes grow about quadratically with the hull's vertex count (10 s each for
    # 3000 points on a sphere, all on the hull): past _HULL_CAP vertices they choose the
    # orientation from a fixed subset of the hull; the box's extent is then taken over every point
    Po = P
    if hull is not None and len(hull.vertices) > _HULL_CAP:
        Po = P[np.sort(np.random.default_rng(0).choice(hull.vertices, _HULL_CAP, replace=False))]
    v3 = o3d.utility.Vector3dVector(Po)
    try:
        ob = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(v3)
        cands.append(_box_from_frame(P, np.asarray(ob.R), "open3d_minimal"))
    except Exception as e:
        log.info("open3d minimal box failed: %s", e)
    try:
        tb = o3d.t.geometry.OrientedBoundingBox.create_from_points(
            o3d.core.Tensor(Po), method=o3d.t.geometry.MINIMAL_JYLANKI)
        cands.append(_box_from_frame(P, tb.rotation.numpy().astype(np.float64), "jylanki"))
    except Exception as e:
        log.info("Jylanki box not available: %s", e)
    good = []
    for b in cands:
        q = (P - b.centre) @ b.axes
        if np.all(np.abs(q) <= b.dimensions / 2 + tolerance + 1e-9 * b.dimensions.max()):
            good.append(b)
        else:
            log.info("%s box rejected: points outside", b.method)
    best = min(good or [pca], key=lambda b: b.volume)
    if best.dimensions[-1] <= 0:
        raise ValueError("cloud is flat or degenerate (zero-thickness box)")
    return best, pca
