"""Scene segmentation for bin picking and tables: support-plane removal, Euclidean clusters, and a
split of touching objects at concave creases (convexity of neighbouring normals, after LCCP).

Euclidean clustering joins objects that touch (stacked boxes, parts side by side). Between two
touching convex objects the surface folds inwards (a concave crease); inside one object it is
smooth or folds outwards. ``split_touching`` removes the points on concave creases, takes the
connected components of what remains, and gives the crease points back to the nearest component.
A concave crease is also found inside one non-convex object (an L-bracket's inner corner), so
parts are kept apart only where one part's surface runs on past the end of their crease.

Metres inside; normals oriented towards the viewpoint (the camera) when it is known or the cloud
looks like a view from the origin, else outwards from each cluster.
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
    ``tolerance`` Euclidean clustering gap; ``split`` touching objects at concave creases, with
    normals oriented towards ``viewpoint`` (the camera position in the cloud's frame). ``None``:
    unknown; the origin when the cloud looks like a view from it (camera frame), else normals point
    out of each cluster (clouds sampled on all sides, viewpoint unknown)."""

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
    viewpoint: tuple[float, float, float] | None = None
    seed: int = 0


def _convex_pieces(P, N, nb, k, smooth_deg, min_points):
    """Labels (N,) of the parts left when points on concave creases are removed (crease points
    and parts under ``min_points`` join the nearest part), and the crease edges (a, b, is_crease)."""
    n = len(P)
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
    uniq, cnt = np.unique(lab[lab >= 0], return_counts=True)
    big = uniq[cnt >= min_points]
    keep = np.isin(lab, big)
    if not keep.any():
        return np.zeros(n, dtype=np.int64), a, b, crease_edge
    remap = -np.ones(lab.max() + 1, dtype=np.int64)
    remap[big] = np.arange(len(big))
    out = np.where(keep, remap[np.maximum(lab, 0)], -1)
    rest = np.flatnonzero(~keep)
    if len(rest):
        _, j = cKDTree(P[keep]).query(P[rest], k=1)
        out[rest] = out[np.flatnonzero(keep)[j]]
    return out, a, b, crease_edge


def _surface_continues(P, N, lab, crease_pts, i, j, spacing, depth=0) -> bool:
    """True when the face of part ``i`` or ``j`` along their shared concave crease (fitted as a
    line) runs on past an end of it: one object's face continues beside the other, so they are two
    objects touching. Inside one rigid object (an L-bracket's inner corner) both faces end where
    the crease ends. Only points facing like the part's face beside the crease count (not a side
    face meeting the crease end); a bent crease is tested arm by arm; creases shorter than 8 sample
    spacings are no evidence."""
    if len(crease_pts) < 5:
        return False
    Q = P[crease_pts]
    c0 = Q.mean(0)
    _, sv, vt = np.linalg.svd(Q - c0, full_matrices=False)
    u = vt[0]
    if depth < 1 and len(crease_pts) >= 20 and sv[1] / np.sqrt(len(Q)) > 1.5 * spacing:
        # a bent crease (a box on a box seen across a corner): test each arm, told apart by normals
        from scipy.cluster.vq import kmeans2

        _, arm = kmeans2(N[crease_pts], 2, seed=0, minit="++")
        return any(_surface_continues(P, N, lab, crease_pts[arm == g], i, j, spacing, depth + 1) for g in (0, 1))
    t = (Q - c0) @ u
    lo, hi = np.percentile(t, [2.0, 98.0])
    if hi - lo < 8.0 * spacing:
        return False  # a short crease: a small feature (a boss on a plate) is kept with its part
    margin, reach = 2.0 * spacing, 8.0 * spacing
    need = 5
    for part in (i, j):
        sel = np.flatnonzero(lab == part)
        Y = P[sel] - c0
        ty = Y @ u
        off = np.linalg.norm(Y - np.outer(ty, u), axis=1)
        beside = (off > 2.0 * spacing) & (off < 6.0 * spacing) & (ty > lo) & (ty < hi)
        if not beside.any():
            continue
        n_face = N[sel[beside]].sum(0)  # the part's face along the crease, clear of blended normals
        n_face /= max(np.linalg.norm(n_face), 1e-12)
        near = off < 2.0 * spacing
        past = ((ty < lo - margin) & (ty > lo - reach)) | ((ty > hi + margin) & (ty < hi + reach))
        same_face = N[sel] @ n_face > np.cos(np.radians(30.0))
        if int((near & past & same_face).sum()) >= need:
            return True
    return False


def split_touching(points: np.ndarray, normals: np.ndarray, *, k: int = 10, smooth_deg: float = 15.0,
                   min_points: int = 30) -> np.ndarray:
    """Labels (N,) of the objects in one cluster (0..m-1).

    A neighbour edge is a concave crease when the normals (oriented outwards, e.g. towards the
    camera) differ by more than ``smooth_deg`` degrees and fold inwards
    ((n_a - n_b) . (p_a - p_b) < 0). Points on creases are removed and the rest split into connected
    parts (at least ``min_points``); crease points join the nearest part. A concave crease alone does
    not tell two touching objects from one non-convex object, so two adjacent parts stay apart only
    where one part's surface runs on past an end of the crease they share (a box standing on a
    larger one) and both parts hold at least ``2 * min_points``; otherwise (a bracket's inner
    corner, a small boss, a crease made by badly oriented normals) they are merged back."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    n = len(P)
    if n < 2 * min_points:
        return np.zeros(n, dtype=np.int64)
    k = min(k, n - 1)
    dist, nb = cKDTree(P).query(P, k=k + 1)
    lab, a, b, crease_edge = _convex_pieces(P, N, nb, k, smooth_deg, min_points)
    m = lab.max() + 1
    if m < 2:
        return lab
    spacing = float(np.median(dist[:, k])) / 2.0  # sample spacing (on a grid the k=10th neighbour is 2 steps away)
    cross = lab[a] != lab[b]
    lo_, hi_ = np.minimum(lab[a], lab[b]), np.maximum(lab[a], lab[b])
    pair_id = lo_ * m + hi_
    edges = np.bincount(pair_id[cross], minlength=m * m)
    sizes = np.bincount(lab, minlength=m)
    parent = np.arange(m)

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for pid in np.flatnonzero(edges >= 2 * k):
        i, j = divmod(int(pid), m)
        on = crease_edge & cross & (pair_id == pid)
        crease_pts = np.unique(np.r_[a[on], b[on]])
        small = min(sizes[i], sizes[j]) < 2 * min_points
        if small or not _surface_continues(P, N, lab, crease_pts, i, j, spacing):
            parent[root(i)] = root(j)
    roots = np.array([root(x) for x in range(m)])
    _, merged = np.unique(roots, return_inverse=True)
    return merged[lab].astype(np.int64)


def _seen_from(points: np.ndarray, viewpoint, spacing: float, max_hidden: float = 0.2) -> bool:
    """True when ``points`` look like one view from ``viewpoint``: in front of it (+z, camera
    frame) and few points hidden behind others along nearly the same ray (a cloud sampled on all
    sides of its objects has their far sides hidden)."""
    v = np.asarray(points, dtype=np.float64) - np.asarray(viewpoint, dtype=np.float64)
    r = np.linalg.norm(v, axis=1)
    if len(v) < 10 or (v[:, 2] > 0).mean() < 0.95 or not (r > 0).all():
        return False
    D = v / r[:, None]
    pairs = cKDTree(D).query_pairs(spacing / np.median(r), output_type="ndarray")
    if len(pairs) == 0:
        return True
    i, j = pairs[:, 0], pairs[:, 1]
    jump = np.abs(r[i] - r[j]) > 3.0 * spacing
    hidden = np.unique(np.where(r[i[jump]] > r[j[jump]], i[jump], j[jump]))
    return len(hidden) / len(v) < max_hidden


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
        vp = params.viewpoint
        if vp is None and _seen_from(R[cl_all], (0.0, 0.0, 0.0), params.voxel):
            vp = (0.0, 0.0, 0.0)
        N_all = np.empty((len(R), 3))
        for c in ([cl_all] if vp is not None else clusters):
            wn = estimate_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(R[c])), radius=nr,
                                  max_nn=40, orient="outward" if vp is None else "viewpoint",
                                  viewpoint=vp if vp is not None else (0.0, 0.0, 0.0))
            N_all[c] = np.asarray(wn.normals)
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
