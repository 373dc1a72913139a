"""Local 3D features and keypoints: FPFH descriptors, uniform / ISS / Harris-3D-like keypoints.

Public API (stable):

- ``fpfh(pcd, radius, max_nn=100) -> np.ndarray`` N x 33 (needs normals; computed if absent)
- ``uniform_keypoints(pcd, radius) -> index array`` — one point per cube of edge ``radius``
- ``iss_keypoints(pcd, salient_radius, non_max_radius, gamma_21=0.975, gamma_32=0.975, min_neighbors=5)``
  -> index array
- ``harris3d_response(pcd, radius) -> np.ndarray`` per-point corner response
- ``harris3d_keypoints(pcd, radius, *, rel_threshold=0.01, cluster_radius=None, max_keypoints=50)``
  -> K x 3 points: strong-response regions reduced to one point each (response-weighted centroid)

Radii in metres. Index arrays refer to the points of the cloud passed in.
"""
from __future__ import annotations

import numpy as np

from cellctl.vision.io import _o3d
from cellctl.vision.preprocess import as_pcd, estimate_normals, points_of


def fpfh(pcd, radius: float, max_nn: int = 100) -> np.ndarray:
    """Fast Point Feature Histograms (Rusu 2009), N x 33 float64. ``pcd`` should carry oriented
    normals (see preprocess.estimate_normals); without them normals are estimated at radius/2
    and oriented outwards from the centroid."""
    o3d = _o3d()
    pcd = as_pcd(pcd)
    if not pcd.has_normals():
        pcd = estimate_normals(pcd, radius / 2.0, orient="outward")
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    return np.asarray(f.data).T.copy()


def to_o3d_feature(desc: np.ndarray):
    """N x D descriptor array -> ``open3d.pipelines.registration.Feature``."""
    o3d = _o3d()
    f = o3d.pipelines.registration.Feature()
    f.data = np.ascontiguousarray(np.asarray(desc, dtype=np.float64).T)
    return f


def uniform_keypoints(pcd, radius: float) -> np.ndarray:
    """Uniform sampling (PCL UniformSampling): in each occupied cube of edge ``radius`` keep the point
    nearest the cube's centroid. Returns sorted indices."""
    p = points_of(pcd)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor((p - p.min(0)) / float(radius)).astype(np.int64)
    span = keys.max(0) + 1
    lin = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inv = np.unique(lin, return_inverse=True)
    inv = inv.reshape(-1)
    m = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=m).astype(float)
    cen = np.stack([np.bincount(inv, weights=p[:, k], minlength=m) for k in range(3)], axis=1) / cnt[:, None]
    d = np.linalg.norm(p - cen[inv], axis=1)
    # one sort: group index plus the in-group distance scaled into [0, 1)
    order = np.argsort(inv + d / (d.max() * 1.000001 + 1e-300), kind="stable")
    g = inv[order]
    first = order[np.r_[True, g[1:] != g[:-1]]]
    return np.sort(first)


def iss_keypoints(pcd, salient_radius: float, non_max_radius: float, gamma_21: float = 0.975,
                  gamma_32: float = 0.975, min_neighbors: int = 5) -> np.ndarray:
    """Intrinsic Shape Signature keypoints (Zhong 2009, Open3D's implementation). Returns indices."""
    from scipy.spatial import cKDTree

    o3d = _o3d()
    pcd = as_pcd(pcd)
    kp = o3d.geometry.keypoint.compute_iss_keypoints(
        pcd, salient_radius=float(salient_radius), non_max_radius=float(non_max_radius),
        gamma_21=float(gamma_21), gamma_32=float(gamma_32), min_neighbors=int(min_neighbors))
    q = np.asarray(kp.points)
    if len(q) == 0:
        return np.zeros(0, dtype=np.int64)
    _, idx = cKDTree(points_of(pcd)).query(q)
    return np.unique(idx)


def harris3d_response(pcd, radius: float) -> np.ndarray:
    """Harris-3D corner response per point (PCL HarrisKeypoint3D idea: image gradients replaced
    by surface normals). M = mean of n n^T over neighbours within ``radius``;
    response = det(M) - k trace(M)^2. High at corners where three surfaces meet."""
    from scipy.spatial import cKDTree

    pcd = as_pcd(pcd)
    if not pcd.has_normals():
        pcd = estimate_normals(pcd, radius / 2.0, orient="none")
    p = points_of(pcd)
    n = np.asarray(pcd.normals)
    from scipy.sparse import csr_matrix

    nbrs = cKDTree(p).query_ball_point(p, float(radius))
    counts = np.array([len(nb) for nb in nbrs])
    A = csr_matrix((np.ones(int(counts.sum())), np.concatenate(nbrs).astype(np.int64),
                    np.r_[0, np.cumsum(counts)]), shape=(len(p), len(p)))
    M = (A @ (n[:, :, None] * n[:, None, :]).reshape(-1, 9)) / np.maximum(counts, 1)[:, None]
    M = M.reshape(-1, 3, 3)
    resp = np.linalg.det(M) / np.maximum(np.trace(M, axis1=1, axis2=2), 1e-12)
    resp[counts < 5] = 0.0
    return resp


def harris3d_keypoints(pcd, radius: float, *, rel_threshold: float = 0.01, cluster_radius: float | None = None,
                       max_keypoints: int = 50) -> np.ndarray:
    """Corner keypoints: points with a Harris-3D response above ``rel_threshold`` x the maximum are
    grouped by Euclidean clustering (``cluster_radius``, default ``radius``) and each group becomes
    one point, its response-weighted centroid (the seed's "key regions to single points" step).
    Returns K x 3 points (metres), strongest first, at most ``max_keypoints``."""
    from cellctl.vision.segment import euclidean_clusters

    p = points_of(pcd)
    if len(p) < 5:
        return np.zeros((0, 3))
    r = harris3d_response(pcd, radius)
    top = float(r.max())
    if top <= 0:
        return np.zeros((0, 3))
    strong = np.flatnonzero(r >= rel_threshold * top)
    groups = euclidean_clusters(p[strong], cluster_radius or radius, min_points=1)
    out = []
    for g in groups:
        w = r[strong[g]]
        out.append((float(w.max()), (p[strong[g]] * w[:, None]).sum(0) / w.sum()))
    out.sort(key=lambda t: -t[0])
    return np.array([c for _, c in out[:max_keypoints]]).reshape(-1, 3)
