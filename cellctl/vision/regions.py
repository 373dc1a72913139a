"""Scene segmentation for bin picking and tables: support-plane removal, Euclidean clusters, and a
split of touching objects at concave creases (convexity of neighbouring normals, after LCCP).

Euclidean clustering joins objects that touch (stacked boxes, parts side by side). Between two
touching convex objects the surface folds inwards (a concave crease); inside one object it is
smooth or folds outwards. ``split_touching`` removes the points on concave creases, takes the
connected components of what remains, and gives the crease points back to the nearest component.

Metres inside; normals oriented towards the viewpoint (the camera).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from cellctl.vision.preprocess import estimate_normals, voxel_down
from cellctl.vision.segment import euclidean_clusters, remove_planes


@dataclass
class Segment:
    """One segment: indices into the input points, its size and axis-aligned extent (metres)."""

    indices: np.ndarray
    centroid: np.ndarray
    extent: np.ndarray

    def to_json(self) -> dict:
        return {"points": int(len(self.indices)), "centroid": self.centroid.round(6).tolist(),
                "extent": self.extent.round(6).tolist()}


@dataclass
class SegmentationParams:
    """Lengths in metres. ``voxel`` sampling; ``plane_distance`` plane inlier band; planes are
    removed while they hold >= ``plane_min_fraction`` of the points and span >= ``plane_min_extent``;
    ``tolerance`` Euclidean clustering gap; ``split`` touching objects at concave creases."""

    voxel: float = 0.005
    plane_distance: float = 0.01
    max_planes: int = 2
    plane_min_fraction: float = 0.15
    plane_min_extent: float = 0.3
    tolerance: float = 0.015
    min_points: int = 50
    split: bool = True
    smooth_deg: float = 15.0
    normal_radius: float | None = None
    viewpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0


def split_touching(points: np.ndarray, normals: np.ndarray, *, k: int = 10, smooth_deg: float = 15.0,
                   min_points: int = 30) -> np.ndarray:
    """Labels (N,) of the convex parts of one cluster; -1 for points left unassigned.

    A neighbour edge is a crease when the normals differ by more than ``smooth_deg`` degrees and
    fold inwards ((n_a - n_b) . (p_a - p_b) < 0). Points on creases are removed, the rest split into
    connected components (at least ``min_points``), and crease points join the nearest component."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    n = len(P)
    if n < 2 * min_points:
        return np.zeros(n, dtype=np.int64)
    k = min(k, n - 1)
    tree = cKDTree(P)
    _, nb = tree.query(P, k=k + 1)
    a = np.repeat(np.arange(n), k)
    b = nb[:, 1:].ravel()
    d = P[a] - P[b]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    cos = np.einsum("ij,ij->i", N[a], N[b])
    convexity = np.einsum("ij,ij->i", N[a] - N[b], d)
    crease_edge = (cos < np.cos(np.radians(smooth_deg))) & (convexity < 0)
    crease = np.zeros(n, dtype=bool)
    crease[a[crease_edge]] = True
    crease[b[crease_edge]] = True
    ok = ~crease[a] & ~crease[b] & ~crease_edge
    g = coo_matrix((np.ones(int(ok.sum()), dtype=np.int8), (a[ok], b[ok])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    lab = np.where(crease, -1, lab)
    # keep components large enough; the rest are reassigned like crease points
    valid = lab >= 0
    uniq, cnt = np.unique(lab[valid], return_counts=True)
    big = uniq[cnt >= min_points]
    keep = np.isin(lab, big)
    if not keep.any():
        return np.zeros(n, dtype=np.int64)
    remap = -np.ones(lab.max() + 1, dtype=np.int64)
    remap[big] = np.arange(len(big))
    out = np.where(keep, remap[np.maximum(lab, 0)], -1)
    rest = np.flatnonzero(~keep)
    if len(rest):
        kt = cKDTree(P[keep])
        _, j = kt.query(P[rest], k=1)
        out[rest] = out[np.flatnonzero(keep)[j]]
    return out


def segment_scene(points: np.ndarray, params: SegmentationParams | None = None):
    """Segment a scene (N x 3 metres): remove support planes, cluster, split touching objects.

    Returns (segments, labels, planes): ``segments`` a list of Segment (largest first) with indices
    into ``points``; ``labels`` (N,) segment number per input point (-1 plane or noise); ``planes``
    the removed planes (cellctl.vision.segment.Plane, inliers index the sampled cloud)."""
    import open3d as o3d

    params = params or SegmentationParams()
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(P).all(1)
    if finite.sum() < 3:
        raise ValueError("scene has fewer than 3 finite points")
    Pf = P[finite]
    pcd = voxel_down(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Pf)), params.voxel)
    S = np.asarray(pcd.points)
    rest, planes = remove_planes(S, params.plane_distance, max_planes=params.max_planes,
                                 min_inliers=float(params.plane_min_fraction), min_extent=params.plane_min_extent,
                                 seed=params.seed)
    R = S[rest]
    lab_s = -np.ones(len(S), dtype=np.int64)
    clusters = euclidean_clusters(R, params.tolerance, min_points=params.min_points)
    next_label = 0
    if params.split and clusters:
        nr = params.normal_radius or 4 * params.voxel
        cl_all = np.concatenate(clusters)
        wn = estimate_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(R[cl_all])), radius=nr,
                              max_nn=40, orient="viewpoint", viewpoint=params.viewpoint)
        N_all = np.empty((len(R), 3))
        N_all[cl_all] = np.asarray(wn.normals)
    for c in clusters:
        if params.split:
            sub = split_touching(R[c], N_all[c], smooth_deg=params.smooth_deg, min_points=params.min_points)
        else:
            sub = np.zeros(len(c), dtype=np.int64)
        for s in np.unique(sub[sub >= 0]):
            lab_s[rest[c[sub == s]]] = next_label
            next_label += 1
    # each input point takes the label of its nearest sample (within one voxel diagonal)
    dist, j = cKDTree(S).query(Pf, k=1)
    lab_f = np.where(dist <= params.voxel * 1.8, lab_s[j], -1)
    labels = -np.ones(len(P), dtype=np.int64)
    labels[np.flatnonzero(finite)] = lab_f
    segs = []
    for s in range(next_label):
        idx = np.flatnonzero(labels == s)
        if len(idx) == 0:
            continue
        q = P[idx]
        segs.append(Segment(idx, q.mean(0), q.max(0) - q.min(0)))
    order = sorted(range(len(segs)), key=lambda i: -len(segs[i].indices))
    relabel = -np.ones(next_label + 1, dtype=np.int64)
    out = []
    for new, i in enumerate(order):
        out.append(segs[i])
        relabel[labels[segs[i].indices[0]]] = new
    labels = np.where(labels >= 0, relabel[np.maximum(labels, 0)], -1)
    return out, labels, planes


def segment_scores(labels: np.ndarray, truth: np.ndarray, objects: list[np.ndarray]):
    """Per ground-truth object: (precision, recall) of the segment that overlaps it most.

    ``labels`` predicted segment per point (-1 none), ``truth`` ground-truth label per point,
    ``objects`` a list of arrays of truth label values forming each object."""
    out = []
    for vals in objects:
        obj = np.isin(truth, vals)
        seg_ids, cnt = np.unique(labels[obj & (labels >= 0)], return_counts=True)
        if len(seg_ids) == 0:
            out.append((0.0, 0.0))
            continue
        s = seg_ids[np.argmax(cnt)]
        inter = float(cnt.max())
        out.append((inter / float((labels == s).sum()), inter / float(obj.sum())))
    return out
