"""Point-cloud preprocessing: crop / pass-through, outlier removal, voxel grid, normals, size and spacing.

All functions take an ``open3d.geometry.PointCloud`` or an N x 3 array (metres) and return an
``open3d.geometry.PointCloud`` (a new object; the input is never modified) unless said otherwise.

Public API (stable):

- ``as_pcd(x) -> PointCloud`` — array or PointCloud -> PointCloud (copy-free for a PointCloud).
- ``crop_box(pcd, min_bound, max_bound, T_box_cloud=None) -> PointCloud``
- ``pass_through(pcd, axis, lo, hi) -> PointCloud``
- ``remove_statistical_outliers(pcd, nb_neighbors=20, std_ratio=2.0) -> PointCloud``
- ``remove_radius_outliers(pcd, radius, min_points=5) -> PointCloud``
- ``voxel_down(pcd, voxel) -> PointCloud``
- ``estimate_normals(pcd, radius, max_nn=30, orient="viewpoint", viewpoint=(0, 0, 0), k_consistent=15)``
- ``diameter(pcd) -> float`` (bounding-box diagonal, metres), ``resolution(pcd) -> float``
  (median nearest-neighbour spacing, metres)
"""
from __future__ import annotations

import contextlib

import numpy as np

from cellctl.vision.io import _o3d


@contextlib.contextmanager
def open3d_threads(n: int):
    """Open3D's thread count set to ``n`` inside the block, restored after. One thread makes its
    RANSAC and ICP reductions sum in one order, so identical inputs give bit-identical results;
    the callers spread independent work over their own threads instead."""
    o3d = _o3d()
    prev = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(prev)


def as_pcd(x):
    """An ``open3d.geometry.PointCloud`` from a PointCloud (returned as is), a Cloud or N x 3 array."""
    o3d = _o3d()
    if isinstance(x, o3d.geometry.PointCloud):
        return x
    if hasattr(x, "to_o3d"):
        return x.to_o3d()
    pts = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))


def points_of(x) -> np.ndarray:
    """N x 3 float64 array of a PointCloud / Cloud / array."""
    if hasattr(x, "points"):
        return np.asarray(x.points, dtype=np.float64)
    return np.asarray(x, dtype=np.float64).reshape(-1, 3)


def select(pcd, mask_or_index):
    """Sub-cloud by boolean mask or index array (keeps normals/colors)."""
    pcd = as_pcd(pcd)
    idx = np.asarray(mask_or_index)
    if idx.dtype == bool:
        idx = np.flatnonzero(idx)
    return pcd.select_by_index(idx.astype(np.int64).tolist())


def crop_box(pcd, min_bound, max_bound, T_box_cloud=None):
    """Keep points inside the axis-aligned box [min_bound, max_bound] (metres).

    With ``T_box_cloud`` (4x4) the box is axis-aligned in the box frame: points are mapped by
    T_box_cloud before the test (an oriented crop)."""
    pcd = as_pcd(pcd)
    p = points_of(pcd)
    if T_box_cloud is not None:
        T = np.asarray(T_box_cloud, dtype=float)
        p = p @ T[:3, :3].T + T[:3, 3]
    lo, hi = np.asarray(min_bound, dtype=float), np.asarray(max_bound, dtype=float)
    if np.any(lo > hi):
        raise ValueError("crop_box: min_bound must not exceed max_bound")
    return select(pcd, np.all((p >= lo) & (p <= hi), axis=1))


def pass_through(pcd, axis, lo: float, hi: float):
    """Keep points with lo <= coordinate <= hi on ``axis`` ("x"/"y"/"z" or 0/1/2), metres."""
    ax = {"x": 0, "y": 1, "z": 2}.get(axis, axis)
    if ax not in (0, 1, 2):
        raise ValueError(f"pass_through: axis must be x, y, z or 0..2, got {axis!r}")
    if lo > hi:
        raise ValueError("pass_through: lo must not exceed hi")
    pcd = as_pcd(pcd)
    c = points_of(pcd)[:, ax]
    return select(pcd, (c >= lo) & (c <= hi))


def remove_statistical_outliers(pcd, nb_neighbors: int = 20, std_ratio: float = 2.0):
    """Drop points whose mean distance to their ``nb_neighbors`` neighbours is more than
    ``std_ratio`` standard deviations above the cloud's mean (PCL's StatisticalOutlierRemoval)."""
    pcd = as_pcd(pcd)
    if len(pcd.points) <= nb_neighbors:
        return pcd
    out, _ = pcd.remove_statistical_outlier(nb_neighbors=int(nb_neighbors), std_ratio=float(std_ratio))
    return out


def remove_radius_outliers(pcd, radius: float, min_points: int = 5):
    """Drop points with fewer than ``min_points`` neighbours within ``radius`` (metres)."""
    pcd = as_pcd(pcd)
    if len(pcd.points) == 0:
        return pcd
    out, _ = pcd.remove_radius_outlier(nb_points=int(min_points), radius=float(radius))
    return out


def voxel_down(pcd, voxel: float):
    """Voxel-grid downsampling: one centroid per occupied cube of edge ``voxel`` (metres)."""
    if voxel <= 0:
        raise ValueError("voxel_down: voxel must be > 0")
    return as_pcd(pcd).voxel_down_sample(float(voxel))


def estimate_normals(pcd, radius: float, max_nn: int = 30, orient: str = "viewpoint",
                     viewpoint=(0.0, 0.0, 0.0), k_consistent: int = 15, cluster_tolerance: float | None = None):
    """Estimate normals from neighbours within ``radius`` (metres, at most ``max_nn``), oriented.

    ``orient``: "viewpoint" — towards ``viewpoint`` (the camera origin for a scan in the camera
    frame); "consistent" — propagated over a k-NN graph (closed models; flipped so that most
    point outwards from the centroid); "outward" — away from the centroid; "cluster-outward" —
    away from the centroid of each Euclidean cluster (``cluster_tolerance``, default 2 x radius;
    for scenes sampled from all sides); "visible" — towards ``viewpoint`` where a point is visible
    from it (hidden-point removal), "cluster-outward" for the hidden ones; "none".
    Returns a new cloud with normals."""
    o3d = _o3d()
    src = as_pcd(pcd)
    out = o3d.geometry.PointCloud(src)
    if len(out.points) < 3:
        return out
    out.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    if orient == "viewpoint":
        out.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=float))
    elif orient in ("consistent", "outward"):
        if orient == "consistent" and len(out.points) > k_consistent + 1:
            try:
                out.orient_normals_consistent_tangent_plane(int(k_consistent))
            except RuntimeError:
                pass
        p = points_of(out)
        n = np.asarray(out.normals)
        if orient == "outward":
            flip = np.sum((p - p.mean(0)) * n, axis=1) < 0
            n[flip] *= -1
        elif np.sum(np.sum((p - p.mean(0)) * n, axis=1) < 0) > len(p) / 2:
            n *= -1
        out.normals = o3d.utility.Vector3dVector(n)
    elif orient == "visible":
        # towards the viewpoint where the point is visible from it (hidden-point removal), else
        # outwards from its cluster's centroid (the far side of objects sampled all round)
        p = points_of(out)
        vp = np.asarray(viewpoint, dtype=float)
        n = np.asarray(out.normals)
        to_vp = np.sum((vp - p) * n, axis=1) < 0
        n[to_vp] *= -1
        D = float(np.linalg.norm(p.max(0) - p.min(0))) + float(np.linalg.norm(p.mean(0) - vp))
        try:
            _, vis = out.hidden_point_removal(vp, 1000.0 * D)
            hidden = np.ones(len(p), dtype=bool)
            hidden[np.asarray(vis, dtype=np.int64)] = False
        except RuntimeError:
            hidden = np.zeros(len(p), dtype=bool)
        if hidden.mean() > 0.02:
            from cellctl.vision.segment import euclidean_clusters

            for c in euclidean_clusters(p, cluster_tolerance or 2.0 * radius, min_points=1):
                h = c[hidden[c]]
                flip = h[np.sum((p[h] - p[c].mean(0)) * n[h], axis=1) < 0]
                n[flip] *= -1
        out.normals = o3d.utility.Vector3dVector(n)
    elif orient == "cluster-outward":
        from cellctl.vision.segment import euclidean_clusters

        p = points_of(out)
        n = np.asarray(out.normals)
        for c in euclidean_clusters(p, cluster_tolerance or 2.0 * radius, min_points=1):
            flip = c[np.sum((p[c] - p[c].mean(0)) * n[c], axis=1) < 0]
            n[flip] *= -1
        out.normals = o3d.utility.Vector3dVector(n)
    elif orient != "none":
        raise ValueError(f"estimate_normals: unknown orient {orient!r}")
    return out


def diameter(pcd) -> float:
    """Axis-aligned bounding-box diagonal (metres); 0 for fewer than 2 points."""
    p = points_of(pcd)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def resolution(pcd, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour spacing (metres) over up to ``sample`` points."""
    from scipy.spatial import cKDTree

    p = points_of(pcd)
    if len(p) < 2:
        return 0.0
    tree = cKDTree(p, balanced_tree=False, compact_nodes=False)
    q = p if len(p) <= sample else p[np.random.default_rng(seed).choice(len(p), sample, replace=False)]
    d, _ = tree.query(q, k=2)
    return float(np.median(d[:, 1]))
