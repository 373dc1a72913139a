"""Local-feature hypotheses for recognition: SHOT-like descriptors with a local reference frame,
FPFH matching, geometric-consistency grouping and Hough voting in the local reference frame.

All functions are vectorized over points (ragged neighbourhoods are flattened). Metres inside.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

AZIMUTH_BINS = 8
ELEVATION_BINS = 2
RADIAL_BINS = 2
COS_BINS = 11
SHOT_DIM = AZIMUTH_BINS * ELEVATION_BINS * RADIAL_BINS * COS_BINS


def _flatten(neigh):
    counts = np.fromiter((len(x) for x in neigh), dtype=np.int64, count=len(neigh))
    owner = np.repeat(np.arange(len(neigh)), counts)
    idx = np.concatenate([np.asarray(x, dtype=np.int64) for x in neigh]) if counts.sum() else np.zeros(0, np.int64)
    return owner, idx, counts


def local_reference_frames(keypoints: np.ndarray, support: np.ndarray, radius: float,
                           tree: cKDTree | None = None) -> np.ndarray:
    """SHOT-style repeatable local reference frames (K x 3 x 3, columns x, y, z).

    Weighted covariance of the support points within ``radius`` metres (weight radius - d),
    eigenvectors sorted by eigenvalue; x and z signs follow the majority of the neighbours."""
    tree = tree or cKDTree(support)
    owner, idx, counts = _flatten(tree.query_ball_point(keypoints, r=radius, return_sorted=False))
    K = len(keypoints)
    d = support[idx] - keypoints[owner]
    dist = np.linalg.norm(d, axis=1)
    w = np.maximum(radius - dist, 0.0)
    wsum = np.bincount(owner, weights=w, minlength=K)
    C = np.zeros((K, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            C[:, a, b] = C[:, b, a] = np.bincount(owner, weights=w * d[:, a] * d[:, b], minlength=K)
    C /= np.maximum(wsum, 1e-12)[:, None, None]
    _, V = np.linalg.eigh(C)                       # ascending eigenvalues
    x = V[:, :, 2]
    z = V[:, :, 0]
    sx = np.bincount(owner, weights=(np.einsum("ij,ij->i", d, x[owner]) >= 0).astype(float) * 2 - 1, minlength=K)
    sz = np.bincount(owner, weights=(np.einsum("ij,ij->i", d, z[owner]) >= 0).astype(float) * 2 - 1, minlength=K)
    x = x * np.where(sx < 0, -1.0, 1.0)[:, None]
    z = z * np.where(sz < 0, -1.0, 1.0)[:, None]
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def shot_descriptors(keypoints: np.ndarray, lrf: np.ndarray, support: np.ndarray,
                     support_normals: np.ndarray, radius: float, tree: cKDTree | None = None) -> np.ndarray:
    """SHOT-like descriptors (K x 352): histograms of cos(normal, LRF z) over 8 azimuth x 2
    elevation x 2 radial volumes of the local reference frame, L2-normalised."""
    tree = tree or cKDTree(support)
    owner, idx, _ = _flatten(tree.query_ball_point(keypoints, r=radius, return_sorted=False))
    K = len(keypoints)
    d = support[idx] - keypoints[owner]
    loc = np.einsum("nji,nj->ni", lrf[owner], d)   # R^T d
    az = ((np.arctan2(loc[:, 1], loc[:, 0]) + np.pi) / (2 * np.pi) * AZIMUTH_BINS).astype(np.int64) % AZIMUTH_BINS
    el = (loc[:, 2] > 0).astype(np.int64)
    rad = (np.linalg.norm(d, axis=1) > radius / 2).astype(np.int64)
    cosv = np.einsum("ij,ij->i", support_normals[idx], lrf[owner][:, :, 2])
    cb = np.clip(((cosv + 1) / 2 * COS_BINS).astype(np.int64), 0, COS_BINS - 1)
    cell = ((az * ELEVATION_BINS + el) * RADIAL_BINS + rad) * COS_BINS + cb
    H = np.bincount(owner * SHOT_DIM + cell, minlength=K * SHOT_DIM).reshape(K, SHOT_DIM).astype(np.float64)
    H /= np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-12)
    return H


def match_features(scene_desc: np.ndarray, model_desc: np.ndarray, *, ratio: float = 0.9,
                   max_matches: int = 1500):
    """Scene -> model nearest-neighbour matches in descriptor space with a ratio test.

    Returns (scene_index, model_index, distance) sorted by distance."""
    tree = cKDTree(model_desc)
    dist, nn = tree.query(scene_desc, k=2)
    ok = dist[:, 0] <= ratio * np.maximum(dist[:, 1], 1e-12)
    s = np.flatnonzero(ok)
    order = np.argsort(dist[s, 0], kind="stable")[:max_matches]
    s = s[order]
    return s, nn[s, 0], dist[s, 0]


def kabsch(A: np.ndarray, B: np.ndarray):
    """Least-squares rotation R and translation t with B ~ R A + t (A, B: N x 3)."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def geometric_consistency_groups(scene_pts: np.ndarray, model_pts: np.ndarray, s_idx: np.ndarray,
                                 m_idx: np.ndarray, *, gc_size: float, min_size: int = 5,
                                 max_groups: int = 40):
    """Geometric-consistency correspondence grouping (Chen & Bhanu, as in PCL's GC grouping).

    Correspondences (ordered by match quality) join a group when their scene and model pair
    distances to every member agree within ``gc_size`` metres. Returns [(R, t, size)]."""
    S, M = scene_pts[s_idx], model_pts[m_idx]
    n = len(S)
    if n < min_size:
        return []
    dS = np.linalg.norm(S[:, None, :] - S[None, :, :], axis=2).astype(np.float32)
    dM = np.linalg.norm(M[:, None, :] - M[None, :, :], axis=2).astype(np.float32)
    C = np.abs(dS - dM) < gc_size
    used = np.zeros(n, dtype=bool)
    out = []
    for seed in range(n):
        if used[seed]:
            continue
        group = [seed]
        for c in np.flatnonzero(C[seed] & ~used):
            if c != seed and C[c, group].all():
                group.append(int(c))
        if len(group) >= min_size:
            g = np.asarray(group)
            R, t = kabsch(M[g], S[g])
            out.append((R, t, float(len(g))))
            used[g] = True
            if len(out) >= max_groups:
                break
    return out


def hough_lrf_groups(scene_pts: np.ndarray, scene_lrf: np.ndarray, model_pts: np.ndarray,
                     model_lrf: np.ndarray, s_idx: np.ndarray, m_idx: np.ndarray, model_ref: np.ndarray,
                     *, bin_size: float, min_votes: int = 4, max_groups: int = 40):
    """3D Hough voting in local reference frames (Tombari & Di Stefano).

    Each correspondence casts a vote for the model reference point (e.g. its centroid) at
    p_s + R_s R_m^T (ref - p_m); votes are binned in ``bin_size`` metre cells, and each peak's
    correspondences give a pose by Kabsch (by the voters' LRF rotations when fewer than 3).
    Returns [(R, t, votes)]."""
    if len(s_idx) == 0:
        return []
    v_loc = np.einsum("nji,nj->ni", model_lrf[m_idx], model_ref[None, :] - model_pts[m_idx])
    votes = scene_pts[s_idx] + np.einsum("nij,nj->ni", scene_lrf[s_idx], v_loc)
    # two staggered grids reduce losses at cell borders
    out = []
    taken = np.zeros(len(s_idx), dtype=bool)
    cand = []
    for shift in (0.0, 0.5):
        cell = np.floor(votes / bin_size + shift).astype(np.int64)
        _, inv, cnt = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        for c in np.flatnonzero(cnt >= min_votes):
            cand.append((int(cnt[c]), shift, np.flatnonzero(inv == c)))
    cand.sort(key=lambda x: -x[0])
    for _, _, mem in cand:
        mem = mem[~taken[mem]]
        if len(mem) < min_votes:
            continue
        if len(mem) >= 3:
            R, t = kabsch(model_pts[m_idx[mem]], scene_pts[s_idx[mem]])
        else:
            Rs = scene_lrf[s_idx[mem]] @ np.transpose(model_lrf[m_idx[mem]], (0, 2, 1))
            U, _, Vt = np.linalg.svd(Rs.sum(0))
            R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
            t = votes[mem].mean(0) - R @ model_ref
        taken[mem] = True
        out.append((R, t, float(len(mem))))
        if len(out) >= max_groups:
            break
    return out
