"""Point-cloud segmentation: RANSAC planes (optionally orientation-constrained), repeated plane removal,
Euclidean clustering and the dominant cluster.

Public API (stable):

- ``Plane`` — (normal unit 3-vector, d) with n . p + d = 0, plus the inlier indices.
- ``fit_plane(pcd, distance, *, axis=None, max_angle_deg=None, iterations=500, seed=0) -> Plane | None``
- ``remove_planes(pcd, distance, *, max_planes=3, min_inliers=..., axis=None, max_angle_deg=None,
  min_extent=0.0, seed=0) -> (rest_index, [Plane, ...])``
- ``euclidean_clusters(pcd, tolerance, *, min_points=10, max_points=None) -> [index array, ...]``
  (largest first)
- ``dominant_cluster(pcd, tolerance, *, min_points=10) -> index array``

Indices refer to the points of the cloud passed in. Seeded: identical inputs give identical results.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.vision.preprocess import points_of


@dataclass
class Plane:
    """A plane n . p + d = 0 (n unit, metres) and the indices of its inliers."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distances (metres) of N x 3 points."""
        return np.asarray(pts) @ self.normal + self.d


def _refine(pts: np.ndarray) -> tuple[np.ndarray, float]:
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    n = vt[2]
    return n, -float(n @ c)


def fit_plane(pcd, distance: float, *, axis=None, max_angle_deg: float | None = None,
              iterations: int = 500, seed: int = 0, candidates: np.ndarray | None = None,
              eval_sample: int = 20000) -> Plane | None:
    """RANSAC plane with inlier threshold ``distance`` (metres), refined by least squares.

    With ``axis`` (3-vector) and ``max_angle_deg``, only planes whose normal is within that angle of
    ±axis are accepted (e.g. axis = up, 10 deg: horizontal tables).
    ``candidates``: restrict to these point indices. Returns None when no plane has >= 3 inliers."""
    pts_all = points_of(pcd)
    idx = np.arange(len(pts_all)) if candidates is None else np.asarray(candidates)
    if len(idx) < 3:
        return None
    pts = pts_all[idx]
    rng = np.random.default_rng(seed)
    ev = pts if len(pts) <= eval_sample else pts[rng.choice(len(pts), eval_sample, replace=False)]
    tri = rng.integers(0, len(pts), size=(int(iterations), 3))
    # half of the samples take their 2nd and 3rd point from the 1st point's grid cell (1/8 of the
    # extent): small planes (walls, faces) get sampled even in a big cloud
    ext = np.maximum(pts.max(0) - pts.min(0), 1e-9)
    cell = np.floor((pts - pts.min(0)) / (ext / 8.0)).clip(0, 7).astype(np.int64)
    key = cell[:, 0] * 64 + cell[:, 1] * 8 + cell[:, 2]
    order = np.argsort(key, kind="stable")
    _, start, count = np.unique(key[order], return_index=True, return_counts=True)
    inv = np.searchsorted(key[order][start], key)
    half = np.arange(len(tri)) % 2 == 1
    a0 = tri[half, 0]
    for col in (1, 2):
        off = (rng.random(half.sum()) * count[inv[a0]]).astype(np.int64)
        tri[half, col] = order[start[inv[a0]] + off]
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-12
    n = n[ok] / nn[ok, None]
    a = a[ok]
    if axis is not None and max_angle_deg is not None:
        ax = np.asarray(axis, dtype=float)
        ax = ax / np.linalg.norm(ax)
        keep = np.abs(n @ ax) >= np.cos(np.radians(max_angle_deg))
        n, a = n[keep], a[keep]
    if len(n) == 0:
        return None
    d = -np.sum(n * a, axis=1)
    best, best_count = None, -1
    for s in range(0, len(n), 256):  # chunks keep memory bounded
        dist = np.abs(ev @ n[s:s + 256].T + d[s:s + 256])
        counts = (dist <= distance).sum(0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best = int(counts[j]), (n[s + j], d[s + j])
    inl = np.flatnonzero(np.abs(pts @ best[0] + best[1]) <= distance)
    if len(inl) < 3:
        return None
    for _ in range(2):  # least-squares refits on the inliers
        nr, dr = _refine(pts[inl])
        if axis is not None and max_angle_deg is not None:
            if abs(nr @ ax) < np.cos(np.radians(max_angle_deg)):
                break
        inl2 = np.flatnonzero(np.abs(pts @ nr + dr) <= distance)
        if len(inl2) < len(inl) * 0.9:
            break
        best, inl = (nr, dr), inl2
    nrm, dd = best
    return Plane(normal=np.asarray(nrm, dtype=float), d=float(dd), inliers=idx[inl])


def remove_planes(pcd, distance: float, *, max_planes: int = 3, min_inliers: int | float = 0.1,
                  axis=None, max_angle_deg: float | None = None, min_extent: float = 0.0,
                  seed: int = 0, iterations: int = 500) -> tuple[np.ndarray, list[Plane]]:
    """Repeatedly fit and remove planes. Stops after ``max_planes`` or when a plane has fewer than
    ``min_inliers`` points (an int, or a float fraction of the input size) or its inliers span less
    than ``min_extent`` metres (bounding-box diagonal; keeps planes of the object itself).
    Returns (indices of the remaining points, planes removed)."""
    pts = points_of(pcd)
    rest = np.arange(len(pts))
    need = int(min_inliers * len(pts)) if isinstance(min_inliers, float) else int(min_inliers)
    need = max(need, 3)
    planes: list[Plane] = []
    for k in range(int(max_planes)):
        pl = fit_plane(pts, distance, axis=axis, max_angle_deg=max_angle_deg, iterations=iterations,
                       seed=seed + k, candidates=rest)
        if pl is None or len(pl.inliers) < need:
            break
        q = pts[pl.inliers]
        if min_extent > 0 and np.linalg.norm(q.max(0) - q.min(0)) < min_extent:
            break
        planes.append(pl)
        rest = np.setdiff1d(rest, pl.inliers, assume_unique=True)
        if len(rest) < 3:
            break
    return rest, planes


def euclidean_clusters(pcd, tolerance: float, *, min_points: int = 10,
                       max_points: int | None = None) -> list[np.ndarray]:
    """Connected components of the graph linking points closer than ``tolerance`` (metres),
    PCL-style Euclidean clustering. Returns index arrays, largest first, sizes within bounds."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = points_of(pcd)
    n = len(pts)
    if n == 0:
        return []
    pairs = cKDTree(pts).query_pairs(float(tolerance), output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    groups = np.split(order, bounds)
    out = [g for g in groups if len(g) >= min_points and (max_points is None or len(g) <= max_points)]
    out.sort(key=lambda g: (-len(g), int(g[0])))
    return out


def dominant_cluster(pcd, tolerance: float, *, min_points: int = 10) -> np.ndarray:
    """Indices of the largest Euclidean cluster (empty array when there is none)."""
    cl = euclidean_clusters(pcd, tolerance, min_points=min_points)
    return cl[0] if cl else np.zeros(0, dtype=np.int64)
