"""Rigid registration: coarse (FPFH + RANSAC, fast global registration, keypoint constellations)
and fine (point-to-point / point-to-plane / generalized ICP, multi-scale, robust kernels).

Convention: every result's ``T`` is T_target_source (p_target = T @ p_source), metres.

Public API (stable):

- ``Registration`` — T, fitness, rmse, method, info.
- ``prepare_features(pcd, voxel, *, normal_radius=None, feature_radius=None, orient="auto",
  viewpoint=(0,0,0), max_nn=100) -> Features`` — voxel-downsampled cloud with normals + FPFH.
- ``coarse_ransac(src, dst, distance, *, mutual=True, max_iterations=100000, confidence=0.999,
  edge_length=0.9, normal_angle_deg=None, seed=0) -> Registration``
- ``coarse_fgr(src, dst, distance, *, iterations=64, seed=0) -> Registration``
- ``coarse_ppf(model, scene_features, voxel, diameter, *, top_k=8, ref_step=5) -> list[Registration]``
  — point-pair-feature voting (``build_ppf_table``, ``ppf_vote``, ``cluster_pose_votes``).
- ``coarse_constellation(src_kp, dst_kp, *, tolerance, n_subsets=..., top_k=15, src_verify=None,
  dst_verify=None, seed=0) -> list[Registration]`` — the keypoint-constellation matcher.
- ``refine_icp(src, dst, T_init, distance, *, method="point_to_plane", kernel="tukey",
  kernel_scale=None, max_iterations=50) -> Registration``
- ``refine_multiscale(src, dst, T_init, voxels, *, method="point_to_plane", kernel="tukey",
  iterations=(50, 30, 20)) -> Registration``
- ``evaluate(src, dst, T, distance) -> (fitness, rmse)``
- ``kabsch(a, b) -> 4x4`` — least-squares rigid transform mapping points a onto b.
"""
from __future__ import annotations

import functools
import itertools
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.vision.features import fpfh, to_o3d_feature
from cellctl.vision.io import _o3d
from cellctl.vision.preprocess import as_pcd, estimate_normals, points_of, voxel_down


@dataclass
class Registration:
    """A rigid registration result: ``T`` = T_target_source (4x4), ``fitness`` = fraction of
    source points with a target point within the inlier distance, ``rmse`` = inlier RMSE (metres)."""

    T: np.ndarray
    fitness: float = 0.0
    rmse: float = math.inf
    method: str = ""
    info: dict = field(default_factory=dict)


@dataclass
class Features:
    """A cloud prepared for feature matching: ``pcd`` (downsampled, oriented normals), ``fpfh``
    (N x 33), the ``voxel`` used (metres)."""

    pcd: object
    fpfh: np.ndarray
    voxel: float

    def o3d_feature(self):
        return to_o3d_feature(self.fpfh)


def orient_auto(pcd):
    """Pick a normal orientation rule for a cloud: towards the origin when the origin lies outside
    the cloud's bounding box (a scan in its camera frame), else outwards from the centroid
    (an object-centred model or scan)."""
    p = points_of(pcd)
    lo, hi = p.min(0), p.max(0)
    pad = 0.05 * (hi - lo)
    inside = bool(np.all(lo - pad <= 0.0) and np.all(hi + pad >= 0.0))
    return "outward" if inside else "viewpoint"


def prepare_features(pcd, voxel: float, *, normal_radius: float | None = None,
                     feature_radius: float | None = None, orient: str = "auto",
                     viewpoint=(0.0, 0.0, 0.0), max_nn: int = 100, downsample: bool = True) -> Features:
    """Downsample at ``voxel`` (metres), estimate normals (radius default 2 voxels, oriented by
    ``orient``: "auto" (see orient_auto), "viewpoint", "outward", "consistent", or "keep" to use
    the cloud's own normals), compute FPFH (radius default 5 voxels)."""
    pcd = as_pcd(pcd)
    down = voxel_down(pcd, voxel) if downsample else pcd
    nr = normal_radius or 2.0 * voxel
    if orient == "keep" and down.has_normals():
        n = np.asarray(down.normals)
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        down.normals = _o3d().utility.Vector3dVector(n / np.maximum(nn, 1e-12))
    else:
        mode = orient_auto(down) if orient in ("auto", "keep") else orient
        down = estimate_normals(down, nr, orient=mode, viewpoint=viewpoint)
    f = fpfh(down, feature_radius or 5.0 * voxel, max_nn=max_nn)
    return Features(pcd=down, fpfh=f, voxel=float(voxel))


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5 ** 0.5) * i
    return np.c_[np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)]


def multiview_features(points, normals, voxel: float, *, n_views: int = 16, feature_radius: float | None = None,
                       max_nn: int = 100) -> Features:
    """FPFH of a complete model as cameras see it: for ``n_views`` viewpoints around the model,
    the points visible from there (hidden-point removal, normals facing the camera) are thinned
    at ``voxel`` and described with neighbours from that view only — so thin walls and
    self-occlusion give the same descriptors as in a single-view scan. Returns the stacked
    view points (model frame, with normals) and their FPFH."""
    from cellctl.vision.features import uniform_keypoints
    from cellctl.vision.io import to_o3d

    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    keep = uniform_keypoints(P, voxel / 2.0)
    P, N = P[keep], N[keep]
    c = P.mean(0)
    D = float(np.linalg.norm(P.max(0) - P.min(0)))
    full = to_o3d(P, N)
    out_p, out_n, out_f = [], [], []
    for d in fibonacci_directions(n_views):
        eye = c + 3.0 * D * d
        try:
            _, vis = full.hidden_point_removal(eye, 300.0 * D)
        except RuntimeError:
            continue
        vis = np.asarray(vis, dtype=np.int64)
        vis = vis[np.sum(N[vis] * (eye - P[vis]), axis=1) > 0]
        if len(vis) < 20:
            continue
        vp, vn = P[vis], N[vis]
        sel = uniform_keypoints(vp, voxel)
        view = to_o3d(vp[sel], vn[sel])
        f = fpfh(view, feature_radius or 5.0 * voxel, max_nn=max_nn)
        out_p.append(vp[sel])
        out_n.append(vn[sel])
        out_f.append(f)
    if not out_p:
        raise ValueError("multiview_features: no view saw the model")
    return Features(pcd=to_o3d(np.vstack(out_p), np.vstack(out_n)), fpfh=np.vstack(out_f), voxel=float(voxel))


def evaluate(src, dst, T, distance: float) -> tuple[float, float]:
    """(fitness, inlier RMSE in metres) of source mapped by T against target, inlier distance in metres."""
    o3d = _o3d()
    r = o3d.pipelines.registration.evaluate_registration(as_pcd(src), as_pcd(dst), float(distance),
                                                         np.asarray(T, dtype=float))
    rmse = float(r.inlier_rmse) if r.fitness > 0 else math.inf
    return float(r.fitness), rmse


def coarse_ransac(src: Features, dst: Features, distance: float, *, mutual: bool = True,
                  max_iterations: int = 100000, confidence: float = 0.999, edge_length: float = 0.9,
                  normal_angle_deg: float | None = None, seed: int = 0, ransac_n: int = 3) -> Registration:
    """FPFH correspondences + RANSAC with pre-rejection (Open3D's edge-length, distance and optional
    normal checkers reject a sample before it is scored). Seeded for reproducibility."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(float(edge_length)),
                reg.CorrespondenceCheckerBasedOnDistance(float(distance))]
    if normal_angle_deg is not None:
        checkers.append(reg.CorrespondenceCheckerBasedOnNormal(math.radians(normal_angle_deg)))
    o3d.utility.random.seed(int(seed))
    r = reg.registration_ransac_based_on_feature_matching(
        src.pcd, dst.pcd, src.o3d_feature(), dst.o3d_feature(), bool(mutual), float(distance),
        reg.TransformationEstimationPointToPoint(False), int(ransac_n), checkers,
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    return Registration(np.asarray(r.transformation).copy(), float(r.fitness),
                        float(r.inlier_rmse) if r.fitness > 0 else math.inf, "ransac",
                        {"correspondences": len(r.correspondence_set)})


def coarse_fgr(src: Features, dst: Features, distance: float, *, iterations: int = 64,
               seed: int = 0) -> Registration:
    """Fast global registration (Zhou 2016) on FPFH correspondences (mutual and tuple tests)."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed))
    opt = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=float(distance),
                                           iteration_number=int(iterations), use_absolute_scale=True)
    r = reg.registration_fgr_based_on_feature_matching(src.pcd, dst.pcd, src.o3d_feature(),
                                                       dst.o3d_feature(), opt)
    return Registration(np.asarray(r.transformation).copy(), float(r.fitness),
                        float(r.inlier_rmse) if r.fitness > 0 else math.inf, "fgr")


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform T (4x4, no scale) with b ≈ T @ a, for K x 3 point sets (K >= 3)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ S @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


@dataclass
class PPFTable:
    """Point-pair features of a model (Drost et al. 2010) with consistently oriented (outward)
    normals: ``points``/``normals`` (M x 3, metres), the sorted quantised pair ``keys`` with the
    reference index ``ref`` and the angle ``alpha`` (radians) of each ordered pair, the
    quantisation (``dist_step`` metres, ``angle_bins`` over [0, pi], ``alpha_bins`` over 2 pi)."""

    points: np.ndarray
    normals: np.ndarray
    keys: np.ndarray
    ref: np.ndarray
    alpha: np.ndarray
    dist_step: float
    angle_bins: int
    alpha_bins: int
    lut_start: np.ndarray = None      # dense key -> first entry in ``keys`` (all possible keys)
    lut_count: np.ndarray = None      # dense key -> number of entries


def _to_x(n: np.ndarray) -> np.ndarray:
    """Rotations (N x 3 x 3) taking each unit normal of ``n`` onto +x (the PPF reference frame)."""
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, x)
    s = np.linalg.norm(axis, axis=1)
    c = n[:, 0]
    ang = np.arctan2(s, c)
    k = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([0.0, 0.0, 1.0]))
    return Rotation.from_rotvec(k * ang[:, None]).as_matrix()


@functools.lru_cache(maxsize=8)
def _angle_bin_lut(bins: int, size: int = 4096) -> np.ndarray:
    """Angle bin (of arccos over [0, pi] in ``bins`` bins) for cosines quantised to ``size`` steps
    (made once per bin count; read-only)."""
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    lut = np.minimum((np.arccos(c) * (bins / math.pi)).astype(np.int32), bins - 1)
    lut.setflags(write=False)
    return lut


def _ppf_keys(d, n1, n2, dist_step, bins):
    """Quantised PPF (distance, angle(n1, d), angle(n2, d), angle(n1, n2)) as one integer key."""
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    inv = 1.0 / np.maximum(dist, 1e-12)
    lut = _angle_bin_lut(bins)
    size = len(lut)

    def b(dot):
        return lut[np.clip(((dot + 1.0) * (size / 2.0)).astype(np.int32), 0, size - 1)]

    f2 = b(np.einsum("ij,ij->i", n1, d) * inv)
    f3 = b(np.einsum("ij,ij->i", n2, d) * inv)
    f4 = b(np.einsum("ij,ij->i", n1, n2))
    return (((dist / dist_step).astype(np.int64) * bins + f2) * bins + f3) * bins + f4


def _ppf_alpha(R, d):
    """Angle about x of the pair vector ``d`` in its reference frame (``R`` N x 3 x 3)."""
    y = np.einsum("nj,nj->n", R[:, 1], d)
    z = np.einsum("nj,nj->n", R[:, 2], d)
    return np.arctan2(z, y)


def build_ppf_table(points, normals, *, dist_step: float, angle_bins: int = 30, alpha_bins: int = 30) -> PPFTable:
    """PPF table of every ordered pair of the sampled model (metres; normals outward)."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    i, j = np.nonzero(~np.eye(len(P), dtype=bool))
    d = P[j] - P[i]
    keys = _ppf_keys(d, N[i], N[j], dist_step, angle_bins)
    alpha = _ppf_alpha(_to_x(N)[i], d)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    n_keys = int(keys[-1]) + 1 if len(keys) else 1
    lut_start = np.searchsorted(keys, np.arange(n_keys)).astype(np.int64)
    lut_count = (np.searchsorted(keys, np.arange(n_keys), side="right") - lut_start).astype(np.int64)
    return PPFTable(P, N, keys, i[order].astype(np.int32), alpha[order].astype(np.float32),
                    float(dist_step), int(angle_bins), int(alpha_bins), lut_start, lut_count)


def ppf_vote(table: PPFTable, scene_pts, scene_nrm, ref_idx, *, radius: float, max_bucket: int = 24,
             chunk: int = 24):
    """Hough voting of scene reference points ``ref_idx`` (each paired with every scene point
    within ``radius`` metres) over (model reference, alpha). Returns the peak pose of each
    reference: (R K x 3 x 3, t K x 3, votes K), p_scene = R p_model + t. Buckets of more than
    ``max_bucket`` model pairs (flat areas) are thinned to that many evenly spread entries, so
    large flat regions do not drown the vote."""

    S = np.asarray(scene_pts, dtype=np.float64)
    Ns = np.asarray(scene_nrm, dtype=np.float64)
    Ns = Ns / np.maximum(np.linalg.norm(Ns, axis=1, keepdims=True), 1e-12)
    ref_idx = np.asarray(ref_idx, dtype=np.int64)
    M, A = len(table.points), table.alpha_bins
    n_keys = len(table.lut_start)
    R_s = _to_x(Ns[ref_idx])
    R_sy, R_sz = np.ascontiguousarray(R_s[:, 1]), np.ascontiguousarray(R_s[:, 2])
    R_m = _to_x(table.normals)
    ref_a = table.ref.astype(np.int64) * A
    # a pair farther apart than the table's last distance bin has a key past the table (the key
    # is distance-major), so it cannot vote: such pairs are not formed (the cut has a margin of
    # 1e-9, the key test below still decides at the boundary)
    B3 = table.angle_bins ** 3
    r_cut = ((n_keys - 1) // B3 + 1) * table.dist_step * (1.0 + 1e-9)
    r2 = min(float(radius), r_cut) ** 2
    X, Y, Z = (np.ascontiguousarray(S[:, k]) for k in range(3))
    outR, outt, outv = [], [], []
    for c0 in range(0, len(ref_idx), chunk):
        rows = range(c0, min(c0 + chunk, len(ref_idx)))
        # the pairs (reference, scene point within the radius, itself excluded) of the chunk in
        # one pass over coordinate columns, row by row in index order
        q = ref_idx[c0:c0 + len(rows)]
        dx, dy, dz = X[None, :] - X[q][:, None], Y[None, :] - Y[q][:, None], Z[None, :] - Z[q][:, None]
        near = dx * dx + dy * dy + dz * dz <= r2
        near[np.arange(len(rows)), q] = False
        loc, nb = np.nonzero(near)
        d = np.stack([dx[loc, nb], dy[loc, nb], dz[loc, nb]], axis=1)
        rg = q[loc]
        key = _ppf_keys(d, Ns[rg], Ns[nb], table.dist_step, table.angle_bins)
        inside = key < n_keys
        key = np.where(inside, key, 0)
        full = np.where(inside, table.lut_count[key], 0)
        hit = full > 0
        loc, d, key, full = loc[hit], d[hit], key[hit], full[hit]
        if len(key) == 0:
            continue
        a_s = np.arctan2(np.einsum("nj,nj->n", R_sz[c0 + loc], d), np.einsum("nj,nj->n", R_sy[c0 + loc], d))
        cnt = np.minimum(full, max_bucket)
        # entry k of a pair's bucket: start + k * (full // cnt), written as one offset per pair
        # plus a running index times the step (integer arithmetic, the same entries)
        step = full // cnt
        first = np.cumsum(cnt) - cnt
        step_r = np.repeat(step, cnt)
        entry = np.repeat(table.lut_start[key] - first * step, cnt) + np.arange(int(first[-1] + cnt[-1])) * step_r
        # the difference is >= 0 after the modulo, so truncation is the floor; the value A (a
        # difference rounded up to 2 pi) wraps to 0. Both angles lie in [-pi, pi] (up to the
        # float32 rounding of the model's), so the modulo is one added 2 pi for a negative
        # difference (the same value numpy's float modulo gives there); the rare difference
        # outside [-2 pi, 2 pi) takes the modulo itself
        x = np.repeat(a_s, cnt) - table.alpha[entry]
        y = np.where(x < 0.0, x + 2 * np.pi, x)
        if len(y) and (y.min() < 0.0 or y.max() >= 2 * np.pi):
            odd = (y < 0.0) | (y >= 2 * np.pi)
            y[odd] = x[odd] % (2 * np.pi)
        ab = (y * (A / (2 * np.pi))).astype(np.int64)
        ab[ab >= A] -= A
        cell = np.repeat(loc * (M * A), cnt) + ref_a[entry] + ab
        n_rows = len(rows)
        acc = np.bincount(cell, minlength=n_rows * M * A).reshape(n_rows, M * A)
        best = acc.argmax(1)
        v = acc[np.arange(n_rows), best].astype(np.float64)
        ok = v > 0
        r_loc, best, v = np.flatnonzero(ok), best[ok], v[ok]
        m = best // A
        al = (best % A + 0.5) * (2 * np.pi / A)
        ca, sa = np.cos(al), np.sin(al)
        Rx = np.zeros((len(al), 3, 3))
        Rx[:, 0, 0] = 1.0
        Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = ca, -sa, sa, ca
        R = np.swapaxes(R_s[c0 + r_loc], 1, 2) @ Rx @ R_m[m]
        t = S[ref_idx[c0 + r_loc]] - np.einsum("nij,nj->ni", R, table.points[m])
        outR.append(R)
        outt.append(t)
        outv.append(v)
    if not outR:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(outR), np.concatenate(outt), np.concatenate(outv)


def cluster_pose_votes(R, t, votes, centre, *, distance: float, angle_deg: float, max_clusters: int = 10):
    """Greedy clustering of voted poses (strongest first): a pose joins the first cluster whose
    representative moves the model ``centre`` to within ``distance`` metres and turns by less than
    ``angle_deg``. Returns [(T 4x4, summed votes)], strongest first; each T is the vote-weighted
    mean of its members (rotation projected back by SVD)."""
    order = np.lexsort((np.arange(len(votes)), -votes))
    c_all = np.einsum("nij,j->ni", R, centre) + t
    cos_min = math.cos(math.radians(angle_deg))
    rep_R = np.zeros((0, 3, 3))
    rep_c = np.zeros((0, 3))
    members: list[list[int]] = []
    for k in order[: 4000]:
        if len(rep_R):
            tr = np.einsum("nij,ij->n", rep_R, R[k])
            ok = (np.linalg.norm(rep_c - c_all[k], axis=1) < distance) & ((tr - 1.0) / 2.0 > cos_min)
            if ok.any():
                members[int(np.flatnonzero(ok)[0])].append(k)
                continue
        rep_R = np.concatenate([rep_R, R[k][None]])
        rep_c = np.concatenate([rep_c, c_all[k][None]])
        members.append([k])
    sums = np.array([votes[m].sum() for m in members])
    out = []
    for j in np.lexsort((np.arange(len(sums)), -sums))[:max_clusters]:
        mem = np.asarray(members[j])
        w = votes[mem]
        U, _, Vt = np.linalg.svd(np.einsum("n,nij->ij", w, R[mem]))
        Ra = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
        ca = (w[:, None] * c_all[mem]).sum(0) / w.sum()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Ra, ca - Ra @ centre
        out.append((T, float(sums[j])))
    return out


def _cached(cache: dict, key, make, limit: int = 8):
    """``cache[key]``, made by ``make()`` on first use; the oldest entry goes when ``limit`` are held."""
    if key not in cache:
        value = make()
        if len(cache) >= limit:
            cache.pop(next(iter(cache)))
        cache[key] = value
    return cache[key]


_PPF_TABLES: dict = {}


def ppf_table(model, voxel: float) -> PPFTable:
    """``build_ppf_table`` of a complete model with outward normals sampled at ``voxel`` (metres),
    kept in memory per model and voxel."""
    import hashlib

    from cellctl.vision.features import uniform_keypoints

    M = as_pcd(model)
    P = points_of(M)
    key = (hashlib.sha1(np.ascontiguousarray(P).tobytes()).hexdigest(), round(float(voxel), 9))

    def make():
        sel = uniform_keypoints(P, voxel)
        return build_ppf_table(P[sel], np.asarray(M.normals)[sel], dist_step=voxel)

    return _cached(_PPF_TABLES, key, make)


def coarse_ppf(model, scene: Features, voxel: float, diameter: float, *, top_k: int = 8,
               ref_step: int = 5) -> list[Registration]:
    """Point-pair-feature voting (Drost 2010) of a complete model with outward normals in a scene
    whose normals face outwards (a camera view): every ``ref_step``-th scene point votes, the
    per-reference poses are clustered (0.1 D, 20 deg) and the ``top_k`` strongest returned as
    Registrations T_scene_model (fitness = share of the votes). Needs no descriptors, so flat
    parts with few distinctive regions (plates, brackets) still get hypotheses. Deterministic."""
    table = ppf_table(model, voxel)
    sp, sn = points_of(scene.pcd), np.asarray(scene.pcd.normals)
    if len(sp) < 10:
        return []
    refs = np.arange(0, len(sp), max(1, int(ref_step)))
    R, t, votes = ppf_vote(table, sp, sn, refs, radius=diameter)
    if len(votes) == 0:
        return []
    cl = cluster_pose_votes(R, t, votes, table.points.mean(0), distance=0.1 * diameter, angle_deg=20.0,
                            max_clusters=top_k)
    total = float(votes.sum()) or 1.0
    return [Registration(T, sc / total, math.inf, "ppf", {"votes": sc}) for T, sc in cl]


def coarse_constellation(src_kp: np.ndarray, dst_kp: np.ndarray, *, tolerance: float,
                         subset_size: int | None = None, n_subsets: int = 200, top_k: int = 15,
                         src_verify=None, dst_verify=None, verify_distance: float | None = None,
                         seed: int = 0) -> list[Registration]:
    """Keypoint-constellation matcher for parts with few strong corners (the welding seed's method).

    ``src_kp`` (model keypoints, M x 3) and ``dst_kp`` (scene keypoints, K x 3), metres. Pairwise
    distances are the features: for subsets of the scene's keypoint pairs (leaving out the pairs of
    one keypoint at a time, so a badly placed keypoint cannot veto the match), every assignment of
    scene keypoints to model keypoints whose pairwise distances agree within ``tolerance`` gets a
    vote. The ``top_k`` most voted assignments are turned into poses (Kabsch) and ranked by
    residual: the keypoint residual, or with ``src_verify``/``dst_verify`` clouds the point-cloud
    fit — which separates symmetric duplicates that have equal keypoint distances.
    Returns Registrations T_dst_src, best first (empty when nothing matches)."""
    P = np.asarray(src_kp, dtype=float).reshape(-1, 3)
    Q = np.asarray(dst_kp, dtype=float).reshape(-1, 3)
    if len(P) < 3 or len(Q) < 3:
        return []
    rng = np.random.default_rng(seed)
    k = min(len(Q), subset_size or min(len(Q), 6))
    DP = np.linalg.norm(P[:, None] - P[None], axis=-1)
    DQ = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
    votes: dict[tuple, int] = {}

    def assignments(qidx):
        # depth-first search over model keypoints consistent with every pairwise distance so far
        out = []

        def dfs(i, chosen):
            if i == len(qidx):
                out.append(tuple(chosen))
                return
            for m in range(len(P)):
                if m in chosen:
                    continue
                if all(abs(DP[m, chosen[j]] - DQ[qidx[i], qidx[j]]) <= tolerance for j in range(i)):
                    chosen.append(m)
                    dfs(i + 1, chosen)
                    chosen.pop()
                    if len(out) > 2000:
                        return

        dfs(0, [])
        return out

    subsets = set()
    all_idx = list(range(len(Q)))
    if math.comb(len(Q), k) <= n_subsets:
        subsets = set(itertools.combinations(all_idx, k))
    else:
        while len(subsets) < n_subsets:
            subsets.add(tuple(sorted(rng.choice(len(Q), k, replace=False).tolist())))
    for sub in sorted(subsets):
        # leave-one-out sub-constellations tolerate one misplaced keypoint
        for drop in [None, *sub] if k > 3 else [None]:
            q = [i for i in sub if i != drop]
            for a in assignments(q):
                key = tuple(sorted(zip(q, a)))
                votes[key] = votes.get(key, 0) + 1
    if not votes:
        return []
    ranked = sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))[: max(top_k * 4, top_k)]
    results: list[Registration] = []
    seen = []
    for key, v in ranked:
        qi = [a for a, _ in key]
        mi = [b for _, b in key]
        T = kabsch(P[mi], Q[qi])
        res = float(np.sqrt(np.mean(np.sum((P[mi] @ T[:3, :3].T + T[:3, 3] - Q[qi]) ** 2, axis=1))))
        if any(np.allclose(T, s, atol=1e-6) for s in seen):
            continue
        seen.append(T)
        r = Registration(T, 0.0, res, "constellation", {"votes": v, "pairs": len(key), "kp_residual": res})
        results.append(r)
        if len(results) >= top_k:
            break
    if src_verify is not None and dst_verify is not None:
        dist = verify_distance or tolerance
        for r in results:
            r.fitness, r.rmse = evaluate(src_verify, dst_verify, r.T, dist)
        results.sort(key=lambda r: (-round(r.fitness, 3), r.rmse))
    else:
        results.sort(key=lambda r: (r.rmse, -r.info["votes"]))
    return results


_METHODS = ("point_to_point", "point_to_plane", "gicp")


def _kernel(name: str | None, scale: float):
    o3d = _o3d()
    reg = o3d.pipelines.registration
    if name in (None, "none", "l2"):
        return None
    kernels = {"tukey": reg.TukeyLoss, "huber": reg.HuberLoss, "cauchy": reg.CauchyLoss,
               "gm": reg.GMLoss, "l1": None}
    if name == "l1":
        return reg.L1Loss()
    if name not in kernels:
        raise ValueError(f"unknown robust kernel {name!r}; known: none, l1, tukey, huber, cauchy, gm")
    return kernels[name](k=float(scale))


def refine_icp(src, dst, T_init, distance: float, *, method: str = "point_to_plane",
               kernel: str | None = "tukey", kernel_scale: float | None = None,
               max_iterations: int = 50, relative_rmse: float = 1e-7) -> Registration:
    """ICP from ``T_init`` with max correspondence ``distance`` (metres).

    ``method``: "point_to_point", "point_to_plane" (target normals; estimated when missing) or
    "gicp" (generalized ICP). ``kernel``: robust loss ("tukey", "huber", "cauchy", "gm", "l1",
    None) with scale ``kernel_scale`` (default distance / 2)."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    if method not in _METHODS:
        raise ValueError(f"unknown ICP method {method!r}; known: {', '.join(_METHODS)}")
    src = as_pcd(src)
    dst = as_pcd(dst)
    k = _kernel(kernel, kernel_scale or distance / 2.0)
    if method == "point_to_point":
        est = reg.TransformationEstimationPointToPoint(False)
    elif method == "point_to_plane":
        if not dst.has_normals():
            dst = estimate_normals(dst, 3.0 * distance, orient="none")
        est = reg.TransformationEstimationPointToPlane(k) if k is not None else reg.TransformationEstimationPointToPlane()
    else:
        for c in (src, dst):
            if not c.has_normals():
                c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * distance, max_nn=30))
        est = (reg.TransformationEstimationForGeneralizedICP(k) if k is not None
               else reg.TransformationEstimationForGeneralizedICP())
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=relative_rmse,
                                      max_iteration=int(max_iterations))
    fn = reg.registration_generalized_icp if method == "gicp" else reg.registration_icp
    r = fn(src, dst, float(distance), np.asarray(T_init, dtype=float), est, crit)
    return Registration(np.asarray(r.transformation).copy(), float(r.fitness),
                        float(r.inlier_rmse) if r.fitness > 0 else math.inf, f"icp-{method}")


def refine_multiscale(src, dst, T_init, voxels, *, method: str = "point_to_plane",
                      kernel: str | None = "tukey", iterations=(50, 30, 20),
                      distance_factor: float = 1.5) -> Registration:
    """Coarse-to-fine ICP: at each voxel size v (metres, largest first; 0 = full resolution) both
    clouds are downsampled at v and ICP runs with correspondence distance ``distance_factor`` x v
    (full resolution uses the previous level's distance / 2)."""
    T = np.asarray(T_init, dtype=float)
    src = as_pcd(src)
    dst = as_pcd(dst)
    r = Registration(T, 0.0, math.inf, f"icp-{method}")
    prev = None
    for i, v in enumerate(voxels):
        its = iterations[min(i, len(iterations) - 1)]
        if v > 0:
            s, d = voxel_down(src, v), voxel_down(dst, v)
            dist = distance_factor * v
        else:
            s, d = src, dst
            dist = (prev or 0.01) / 2.0
        if method != "point_to_point" and not d.has_normals():
            d = estimate_normals(d, max(2.0 * v, dist * 2), orient="none")
        r = refine_icp(s, d, T, dist, method=method, kernel=kernel, max_iterations=its)
        T = r.T
        prev = dist
    return r


# ---------------------------------------------------------------- model-to-scene localization
@dataclass
class LocateOptions:
    """Settings of ``locate`` (metres; None = derived from the model diameter D).

    voxel: coarse voxel (default D / voxel_divisor); plane_iterations: RANSAC samples of each
    scene plane search (tables and walls hold most of the points, a few hundred samples find
    them); fine_voxel: voxel of the final ICP (default
    D / 120, never below the scene spacing); inlier_distance: distance for the reported fitness and
    RMSE (default 1.5 fine voxels); hypotheses: RANSAC runs with seeds seed..seed+n-1, each refined
    and scored, the best kept; clusters: up to that many object-sized scene clusters matched on
    their own as extra hypotheses; retry_below / retry_divisor: a second search at voxel
    D / retry_divisor when the confidence is below retry_below; coarse: "ransac", "fgr", "ransac+fgr" or "constellation";
    view_features: for a complete model (mesh template), RANSAC matches FPFH computed per
    simulated camera view from that many directions (0 = FPFH of the whole model);
    surface_verify: hypotheses of a complete model are refined on its camera-facing surface
    samples and scored by normal-consistent fitness less the fraction of model points lying in
    front of the surface the camera saw (free-space violations); final_spacing: a scan used as
    model gets a last point-to-plane pass with both clouds thinned to that many scan spacings
    (1 = full resolution; only crops of more than 8000 points are thinned); ppf_hypotheses: for a
    complete model, that many point-pair-feature voting poses (``coarse_ppf``, every
    ``ppf_ref_step``-th scene point votes) join the hypotheses, and then only
    ``hypotheses_with_ppf`` whole-scene RANSAC runs and ``clusters_with_ppf`` cluster runs (of
    ``cluster_iterations_with_ppf`` iterations each) are made;
    confirm_fitness: early confirmation of a pose by two agreeing hypothesis sources (see the
    pipeline notes; 0 = off; for a complete model the whole-scene RANSAC pose confirms when it
    lands on one of the ``confirm_ppf_top`` strongest voting poses); free_space_scale: free-space violation share that brings the
    confidence of a complete model in a camera view to 0 (0 = no free-space factor);
    boundary_free / boundary_scale: of the model's camera-facing face-outline points, the share
    where the scene runs on in the face's plane (``quality.boundary_continuation``) is tolerated
    up to ``boundary_free``; above it the confidence of a complete model in a camera view falls
    linearly, to 0 at ``boundary_free + boundary_scale`` (``boundary_scale`` 0 = no such factor);
    flip_violation: for a near-revolution model in a camera view, when more than that share of the
    final candidate's camera-facing points lies in front of the surface seen, its 180-deg flip about an
    in-plane axis is searched too (0 = off); revolution_settle: the revolution search keeps the
    current pose without trying other steps when every step more than 10 deg from it screens
    below that share of the best step within 10 deg, and the flip test is not triggered (0 = always
    try the steps); threads:
    worker threads for independent work (the PPF voting beside the whole-scene RANSAC run, the
    hypotheses' refinement and scoring, symmetry probes, revolution steps, quality figures);
    1 = all in the calling thread. The result does not depend on it."""

    voxel: float | None = None
    voxel_divisor: float = 25.0
    fine_voxel: float | None = None
    inlier_distance: float | None = None
    feature_radius_voxels: float = 5.0
    normal_radius_voxels: float = 2.0
    remove_planes: bool = True
    max_planes: int = 2
    plane_iterations: int = 200
    coarse: str = "ransac"
    ppf_hypotheses: int = 8
    ppf_ref_step: int = 5
    hypotheses_with_ppf: int = 1
    clusters_with_ppf: int = 4
    cluster_iterations_with_ppf: int = 10000
    verify_icp_spacing: float = 0.5
    rerank_ratio: float = 0.85
    probe_gate: float = 0.3
    ransac_iterations_with_ppf: int = 20000
    ransac_iterations: int = 40000
    ransac_confidence: float = 0.999
    hypotheses: int = 3
    view_features: int = 16
    surface_verify: bool = True
    final_spacing: float = 1.5
    final_normals: str = "fine_model"
    clusters: int = 8
    confirm_fitness: float = 0.5
    confirm_ppf_top: int = 3
    free_space_scale: float = 0.25
    boundary_free: float = 0.05
    boundary_scale: float = 0.10
    flip_violation: float = 0.05
    revolution_settle: float = 0.6
    threads: int = 2
    retry_below: float = 0.35
    retry_divisor: float | None = 40.0
    icp_method: str = "point_to_plane"
    kernel: str | None = "tukey"
    seed: int = 0
    viewpoint: tuple | None = None


@dataclass
class LocateResult:
    """Pose of the model in the scene: ``T_scene_model`` (p_scene = T @ p_model), ``fitness``
    (fraction of model points with a scene point within ``inlier_distance``), ``rmse`` (metres,
    scene points near the model to the model surface), ``quality`` (see vision.quality), the
    alternative poses scored, timings (s)."""

    T_scene_model: np.ndarray
    fitness: float
    rmse: float
    inlier_distance: float
    quality: dict
    alternatives: list
    timings: dict
    info: dict
    pending: dict = field(default_factory=dict, repr=False)


_POOL = None


def _pool():
    """The module's two worker threads (created on first use). Work handed to them is pure
    (KD-tree queries, ICP and RANSAC in Open3D, numpy), each item computed exactly as it would be
    in the calling thread, so results do not depend on the scheduling."""
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="cellctl-locate")
    return _POOL


class _Now:
    """A finished computation with the interface of a future (``result()``)."""

    def __init__(self, fn, *args):
        self.value = fn(*args)

    def result(self):
        return self.value


def _submit(threads: int, fn, *args):
    """``fn(*args)`` on a worker thread when ``threads`` > 1, else now; ``.result()`` gives the value."""
    return _pool().submit(fn, *args) if threads > 1 else _Now(fn, *args)


def _map(threads: int, fn, items) -> list:
    """``[fn(x) for x in items]``, the items spread over the worker threads when ``threads`` > 1
    (same values, same order)."""
    items = list(items)
    if threads <= 1 or len(items) < 2:
        return [fn(x) for x in items]
    return list(_pool().map(fn, items))


def _onto_seen_surface(T, points, normals, depth_map, viewpoint, voxel: float):
    """``T`` (model to camera view) moved along the ray from ``viewpoint`` through the model's
    centre so that its camera-facing points meet the nearest surface seen in their directions
    (median depth offset, metres); None when the offset is under one ``voxel`` or nothing is seen."""
    q = points @ T[:3, :3].T + T[:3, 3]
    facing = np.sum((normals @ T[:3, :3].T) * (viewpoint - q), axis=1) > 0.0
    a = q[facing] - viewpoint
    a = a[a[:, 2] > 1e-6]
    if len(a) < 10:
        return None
    hit, zmin = depth_map.lookup(depth_map.cells_of(a, depth_map.pix))
    if hit.sum() < 10:
        return None
    dz = float(np.median(zmin[hit] - a[hit, 2]))
    if abs(dz) < voxel:
        return None
    ray = a.mean(0)
    ray /= np.linalg.norm(ray)
    Ts = T.copy()
    Ts[:3, 3] += ray * (dz / max(ray[2], 1e-6))
    return Ts


def _pose_close(Ta, Tb, ang_deg, dist):
    from cellctl.geometry import rotation_angle

    return (rotation_angle(Ta[:3, :3], Tb[:3, :3]) <= math.radians(ang_deg)
            and np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) <= dist)


def _mean_displacement(points, Ta, Tb) -> float:
    """Mean distance (metres) between the model ``points`` placed by Ta and by Tb."""
    P = np.asarray(points, dtype=float)
    D = P @ (Ta[:3, :3] - Tb[:3, :3]).T + (Ta[:3, 3] - Tb[:3, 3])
    return float(np.mean(np.linalg.norm(D, axis=1))) if len(P) else math.inf


def _revolution_centre(points, axis) -> np.ndarray:
    """A point on the axis of a near-revolution model (metres): the centre of the circle fitted
    (algebraic least squares) to its outermost tenth of points around ``axis`` — a missing tooth,
    a key or a notch moves the centroid off the axis, hardly the rim."""
    P = np.asarray(points, dtype=float)
    c0 = P.mean(0)
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    u = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(u) < 0.1:
        u = np.cross(a, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    X, Y = (P - c0) @ u, (P - c0) @ w
    r = np.hypot(X, Y)
    sel = r >= np.quantile(r, 0.9)
    if sel.sum() < 3:
        return c0
    A = np.c_[X[sel], Y[sel], np.ones(int(sel.sum()))]
    sol = np.linalg.lstsq(A, -(X[sel] ** 2 + Y[sel] ** 2), rcond=None)[0]
    if not np.all(np.isfinite(sol)):
        return c0
    return c0 - 0.5 * sol[0] * u - 0.5 * sol[1] * w


_FINE_MODELS: dict = {}
_RESOLUTIONS: dict = {}
_RESOLUTION_LOCK = threading.Lock()
_MODEL_FEATURES: dict = {}


def _points_key(pcd) -> str:
    """SHA-1 of a cloud's points (the in-memory caches' key)."""
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(points_of(pcd)).tobytes()).hexdigest()


def _model_resolution(pcd) -> float:
    """``preprocess.resolution`` of a model cloud, kept in memory per point set."""
    from cellctl.vision.preprocess import resolution

    key = _points_key(pcd)
    with _RESOLUTION_LOCK:
        # one computation per point set even when two worker threads ask at once
        return _cached(_RESOLUTIONS, key, lambda: resolution(pcd), limit=32)


def _near_surface(cloud, model_pts, T_model_cloud, distance: float, tree=None):
    """The points of ``cloud`` lying within ``distance`` (metres) of a model point once mapped by
    T_model_cloud (the whole cloud when fewer than 10 are). ``tree``: a cKDTree of ``model_pts``
    when the caller has one."""
    from scipy.spatial import cKDTree

    P = points_of(cloud)
    if len(P) == 0:
        return cloud
    q = P @ T_model_cloud[:3, :3].T + T_model_cloud[:3, 3]
    d, _ = (tree if tree is not None else cKDTree(model_pts)).query(q, distance_upper_bound=distance, workers=2)
    idx = np.flatnonzero(np.isfinite(d))
    return cloud.select_by_index(idx.tolist()) if len(idx) >= 10 else cloud


def _final_model(M, mf_pts, mf_nrm, thin: bool, opt, tree=None) -> tuple:
    """(model spacing in metres, the dense model of a scan's last ICP pass with normals): the
    model thinned to ``opt.final_spacing`` spacings when ``thin``; normals of the nearest
    fine-model point (``final_normals="fine_model"``) or estimated on it. ``tree``: a cKDTree of
    ``mf_pts`` when the caller has one."""
    from scipy.spatial import cKDTree

    from cellctl.vision.features import uniform_keypoints as _uk

    res_m = _model_resolution(M)
    Mfull = M
    if opt.final_spacing > 1.0 and thin:
        Mfull = M.select_by_index(_uk(M, opt.final_spacing * res_m).tolist())
    if opt.final_normals == "fine_model":
        # normals of the nearest fine-model point (estimated there already, over a wider
        # neighbourhood): no second normal estimation on the dense model
        _, jn = (tree if tree is not None else cKDTree(mf_pts)).query(points_of(Mfull), workers=2)
        Mfull = _o3d().geometry.PointCloud(Mfull)
        Mfull.normals = _o3d().utility.Vector3dVector(mf_nrm[jn])
    else:
        Mfull = estimate_normals(Mfull, max(3.0 * res_m * max(1.0, opt.final_spacing), 1e-6), max_nn=20,
                                 orient="none")
    return res_m, Mfull


def prepare_fine_model(model, fine_voxel: float, *, has_normals: bool):
    """The dense model used by the final ICP: thinned to ``fine_voxel`` (metres) with normals
    (the model's own when ``has_normals``, else estimated, unoriented)."""
    from cellctl.vision.features import uniform_keypoints

    M = as_pcd(model)
    res = _model_resolution(M)
    if res < 0.7 * fine_voxel:
        M = M.select_by_index(uniform_keypoints(M, fine_voxel).tolist())
        res = fine_voxel
    if not has_normals:
        M = estimate_normals(M, max(2 * fine_voxel, 2.5 * res), orient="none")
    return M


def locate(model, scene, *, model_has_normals: bool | None = None, model_features: Features | None = None,
           fine_model=None, options: LocateOptions | None = None,
           model_view_features: Features | None = None) -> LocateResult:
    """Find the rigid pose of ``model`` (PointCloud / N x 3, metres; a template from
    vision.models or a scan) in ``scene`` (PointCloud / N x 3, metres); see ``locate_once``.
    When the confidence stays below ``options.retry_below``, the search is repeated once with the
    finer coarse voxel D / ``options.retry_divisor`` (small overlaps need more detail) and the
    more confident result is kept (``info["retried"]``). For a complete model (outward normals)
    in a camera view the final confidence is then multiplied by 1 - v / ``free_space_scale``
    (at least 0), v = ``quality["free_space_violation"]`` (see ``quality.free_space_violation``).
    ``model_view_features``: precomputed ``multiview_features`` of a complete model at the coarse
    voxel (e.g. from the model library's cache); computed here when None. Open3D runs on one
    thread inside (bit-identical results for identical inputs); independent work goes to the
    module's worker threads (``options.threads``)."""
    from cellctl.vision.preprocess import open3d_threads

    with open3d_threads(1):
        return _locate(model, scene, model_has_normals=model_has_normals, model_features=model_features,
                       fine_model=fine_model, options=options, model_view_features=model_view_features)


def _locate(model, scene, *, model_has_normals, model_features, fine_model, options, model_view_features):
    """``locate``'s body (Open3D on one thread)."""
    import time

    t0 = time.perf_counter()
    opt = options or LocateOptions()
    res = _locate_with_retry(model, scene, model_has_normals=model_has_normals, model_features=model_features,
                             fine_model=fine_model, options=opt, model_view_features=model_view_features)
    # a complete model in a camera view: the share of its camera-facing points lying clearly in
    # front of the surface the camera saw (it would have hidden it) lowers the confidence; a pose
    # on clutter that lets the model stick out over the table reaches 0.1-0.3, a located part 0.01
    from cellctl.vision import quality as Q
    from cellctl.vision.preprocess import points_of as _pts

    M = as_pcd(model)
    keep = M.has_normals() if model_has_normals is None else model_has_normals
    S = as_pcd(scene)
    camera = opt.viewpoint is not None or orient_auto(S) == "viewpoint"
    # the boundary-continuation share of the pose kept (a worker computes it beside the free space)
    boundary = None
    if keep and opt.boundary_scale > 0 and camera:
        boundary = _submit(opt.threads, _boundary_share, M, S, res.T_scene_model, res.inlier_distance,
                           res.info["diameter"], opt, res.info["support_planes"])
    pending = res.pending.pop("free_space", None)
    if keep and opt.free_space_scale > 0 and camera:
        pix = max(2.0 * res.info["fine_voxel"], 2.0 * res.info.get("scene_spacing", 0.0))
        viol = pending.result() if pending is not None else Q.free_space_violation(
            _pts(M), np.asarray(M.normals), S, res.T_scene_model, 2.0 * res.inlier_distance, pixel=pix,
            viewpoint=opt.viewpoint if opt.viewpoint is not None else (0, 0, 0))
        res.quality["free_space_violation"] = viol
        res.quality["confidence"] = float(res.quality["confidence"] * max(0.0, 1.0 - viol / opt.free_space_scale))
        res.timings["free_space"] = time.perf_counter() - t0 - res.timings["total"]
    # the same kind of model and view: a pose that lays the model flush into a larger surface
    # (an L-bracket into a box corner) leaves that surface running on past the model's outline
    if boundary is not None:
        t_b = time.perf_counter()
        cont = boundary.result()
        res.quality["boundary_continuation"] = cont
        res.quality["confidence"] = float(res.quality["confidence"] * min(1.0, max(
            0.0, 1.0 - (cont - opt.boundary_free) / opt.boundary_scale)))
        res.timings["boundary"] = time.perf_counter() - t_b
    return res


_BOUNDARIES: dict = {}
_BOUNDARY_LOCK = threading.Lock()


def _model_boundary(M, D: float, offset: float):
    """``quality.face_boundary`` of a complete model ``M`` on its samples thinned to D / 120, kept
    in memory per model and ``offset`` (one computation even when two threads ask at once)."""
    from cellctl.vision import quality as Q
    from cellctl.vision.features import uniform_keypoints

    step = D / 120.0

    def make():
        Ms = M.select_by_index(uniform_keypoints(M, step).tolist())
        return Q.face_boundary(points_of(Ms), np.asarray(Ms.normals), step, offset)

    key = (_points_key(M), round(float(step), 9), round(float(offset), 9))
    with _BOUNDARY_LOCK:
        return _cached(_BOUNDARIES, key, make)


def _boundary_share(M, S, T, d_in: float, D: float, opt, planes=()) -> float:
    """``quality.boundary_continuation`` of a complete model ``M`` at pose ``T`` in scene ``S``:
    the model's face outlines (``_model_boundary``), the continuation looked for 3 inlier distances
    (at least 4.5 x D / 120) beyond them; a continuation on one of the scene's removed ``planes``
    does not count."""
    from cellctl.vision import quality as Q

    offset = max(3.0 * d_in, 4.5 * D / 120.0)
    return Q.boundary_continuation(_model_boundary(M, D, offset), S, T, d_in, offset, planes=planes,
                                   viewpoint=opt.viewpoint if opt.viewpoint is not None else (0, 0, 0))


def _locate_with_retry(model, scene, *, model_has_normals, model_features, fine_model, options,
                       model_view_features) -> LocateResult:
    """``locate_once``, repeated at the finer voxel when the confidence stays low (see ``locate``).
    A scan used as model whose two whole-scene RANSAC runs at the usual voxel disagree (a small
    overlap; the usual voxel then rarely gives a confident pose) is searched at the finer voxel
    first: that result is kept when its own two runs agree and its confidence reaches
    ``retry_below``; otherwise the usual search runs and the more confident result is kept, as
    for any other retry."""
    from dataclasses import replace

    import time

    opt = options
    M = as_pcd(model)
    scan = not (M.has_normals() if model_has_normals is None else model_has_normals)
    can_retry = bool(opt.retry_divisor and opt.voxel is None and opt.retry_divisor != opt.voxel_divisor)
    kw = dict(model_has_normals=model_has_normals, fine_model=fine_model)
    finer = None
    t_look = 0.0
    if scan and can_retry and opt.confirm_fitness > 0:
        t0 = time.perf_counter()
        first = locate_once(M, scene, model_features=model_features, options=opt,
                            model_view_features=model_view_features, confirmed_only=True, **kw)
        t_look = time.perf_counter() - t0
        if first is None:
            finer = locate_once(M, scene, options=replace(opt, voxel_divisor=opt.retry_divisor), **kw)
            finer.info["retried"] = True
            finer.timings["first_look"] = t_look
            finer.timings["total"] += t_look
            if finer.timings.get("confirmed") and finer.quality["confidence"] >= opt.retry_below:
                return finer
            first = locate_once(M, scene, model_features=model_features, options=opt,
                                model_view_features=model_view_features, **kw)
    else:
        first = locate_once(M, scene, model_features=model_features, options=opt,
                            model_view_features=model_view_features, **kw)
    first.info["retried"] = False
    if can_retry and first.quality["confidence"] < opt.retry_below:
        second = finer or locate_once(M, scene, options=replace(opt, voxel_divisor=opt.retry_divisor), **kw)
        second.info["retried"] = True
        second.timings["first_attempt"] = first.timings["total"]
        second.timings["total"] += first.timings["total"]
        if second.quality["confidence"] > first.quality["confidence"]:
            return second
        first.info["retried"] = True
        first.timings["total"] = second.timings["total"]
    elif finer is not None:
        first.timings["total"] += finer.timings["total"]
    return first


def locate_once(model, scene, *, model_has_normals: bool | None = None, model_features: Features | None = None,
                fine_model=None, options: LocateOptions | None = None,
                model_view_features: Features | None = None,
                confirmed_only: bool = False) -> LocateResult | None:
    """Find the rigid pose of ``model`` (PointCloud / N x 3, metres; a template from
    vision.models or a scan) in ``scene`` (PointCloud / N x 3, metres). The model may be a small
    part of a cluttered scene, in any pose. ``confirmed_only``: for a scan used as model, return
    None as soon as its two whole-scene RANSAC runs disagree (no confirmation; see
    ``_locate_with_retry``).

    Steps: coarse voxel from the model diameter; the scene's large planes (wider than 1.5 model
    diameters: tables, floors, walls) removed for matching; normals + FPFH; several seeded RANSAC
    (and/or FGR) hypotheses, each refined by a point-to-plane ICP; the best by fitness; final
    multi-scale ICP of the scene around the pose onto the dense model (robust kernel); quality
    (fitness, RMSE, overlap, confidence, ambiguity). Identical inputs give identical results."""
    import time

    from cellctl.vision import quality as Q
    from cellctl.vision.preprocess import (
        diameter,
        remove_statistical_outliers,
        resolution,
    )
    from cellctl.vision.segment import remove_planes

    opt = options or LocateOptions()
    t0 = time.perf_counter()
    tm: dict = {}
    M = as_pcd(model)
    S = as_pcd(scene)
    if len(M.points) < 10 or len(S.points) < 10:
        raise ValueError("locate needs at least 10 model and 10 scene points")
    D = diameter(M)
    v = opt.voxel or D / opt.voxel_divisor
    keep_normals = M.has_normals() if model_has_normals is None else model_has_normals
    # a scan used as model: the share of it one camera sees and its dense model at the usual fine
    # voxel (D / 120; a coarser scene spacing makes it coarser, then it is made again) depend on
    # the model only; with worker threads they are prepared beside the scene's preparation
    early: dict = {}
    if keep_normals and opt.threads > 1 and opt.boundary_scale > 0:
        # a complete model's face outlines (for the boundary test at the end; the usual offset,
        # the one a scene spacing finer than D / 120 gives) are found on a worker meanwhile
        early["boundary"] = _submit(opt.threads, _model_boundary, M, D, 4.5 * D / 120.0)
    if not keep_normals and opt.threads > 1:
        early["view_full"] = _submit(opt.threads, Q.max_view_fraction, M)
        if fine_model is None and opt.fine_voxel is None:
            gkey = (_points_key(M), round(float(D / 120.0), 9), False)
            if gkey not in _FINE_MODELS:
                early["fine"] = (gkey, _submit(opt.threads, lambda: prepare_fine_model(M, D / 120.0, has_normals=False)))
    # coarse stage: downsample, remove big planes, features
    # the voxelised scene with its planes is kept for the free-space and explained-share
    # checks; the statistical filter runs on what is left once the planes are gone (fewer points)
    Sd = voxel_down(S, v)
    Sd_all = Sd
    planes_removed = 0
    support_planes: list = []
    if opt.remove_planes and len(Sd.points) > 50:
        # planes are searched in a sparser copy (2 voxels; tables dominate the point count), then
        # every point of the scene within the inlier distance of a found plane is removed
        sd_pts = points_of(Sd)
        sparse = voxel_down(Sd, 2.0 * v) if len(sd_pts) > 4000 else Sd
        _, planes = remove_planes(sparse, 0.8 * v, max_planes=opt.max_planes, min_inliers=0.08,
                                  min_extent=1.5 * D, seed=opt.seed, iterations=opt.plane_iterations)
        on_plane = np.zeros(len(sd_pts), dtype=bool)
        for pl in planes:
            on_plane |= np.abs(sd_pts @ pl.normal + pl.d) <= 0.8 * v
        rest = np.flatnonzero(~on_plane)
        if planes and len(rest) >= 0.3 * len(voxel_down(M, v).points):
            Sd = Sd.select_by_index(rest.tolist())
            planes_removed = len(planes)
            support_planes = [(np.asarray(pl.normal, dtype=float).tolist(), float(pl.d)) for pl in planes]
    Sd = remove_statistical_outliers(Sd, 16, 2.5)
    if len(Sd.points) < 10:     # e.g. every point in one spot: no normals, no features
        raise ValueError(f"scene has {len(Sd.points)} points at the {v * 1e3:.3g} mm sampling step; need at least 10")
    tm["scene_prep"] = time.perf_counter() - t0
    vp = opt.viewpoint if opt.viewpoint is not None else (0.0, 0.0, 0.0)
    fr, nr = opt.feature_radius_voxels * v, opt.normal_radius_voxels * v
    mf = model_features
    # normals and FPFH are computed point by point (no sums across points), so Open3D may use
    # both cores here with the same result; nothing else of this call runs yet
    from cellctl.vision.preprocess import open3d_threads

    with open3d_threads(2 if opt.threads > 1 else 1):
        if mf is None:
            # kept in memory per model and voxel (the same model located again)
            mkey = (_points_key(M), round(float(v), 9), round(float(nr), 9), round(float(fr), 9), bool(keep_normals))
            mf = _cached(_MODEL_FEATURES, mkey, lambda: prepare_features(
                M, v, normal_radius=nr, feature_radius=fr, orient="keep" if keep_normals else "auto"))
        sf = prepare_features(Sd, v, normal_radius=nr, feature_radius=fr, orient="auto", viewpoint=vp,
                              downsample=False)
    # a scene sampled all round (many points hidden from the viewpoint) gets a second set of
    # features with the far sides oriented outwards; both sets give hypotheses
    sf_alt = None
    if opt.viewpoint is None and orient_auto(Sd) == "viewpoint" and len(Sd.points) > 50:
        sp_ = points_of(Sd)
        span = float(np.linalg.norm(sp_.max(0) - sp_.min(0)) + np.linalg.norm(sp_.mean(0)))
        try:
            _, vis = Sd.hidden_point_removal(np.zeros(3), 1000.0 * span)
            hidden_frac = 1.0 - len(vis) / len(sp_)
        except RuntimeError:
            hidden_frac = 0.0
        if hidden_frac > 0.2:
            # normals now (the scoring and the voting use them), descriptors only when needed
            sf_alt = Features(pcd=estimate_normals(Sd, nr, orient="visible", viewpoint=vp), fpfh=None, voxel=float(v))
    # a complete model is matched with the descriptors a camera would see (one side of a thin
    # wall per view), not those of both faces at once
    rf = mf
    if opt.view_features > 0 and keep_normals and model_view_features is not None:
        rf = model_view_features
    elif opt.view_features > 0 and keep_normals:
        rf = multiview_features(points_of(M), np.asarray(M.normals), v, n_views=opt.view_features,
                                feature_radius=fr)
    tm["features"] = time.perf_counter() - t0 - tm["scene_prep"]
    # verification set-up: hypotheses are refined and scored as soon as they exist (on the worker
    # threads while the next hypothesis sources run)
    from scipy.spatial import cKDTree

    nth = max(1, int(opt.threads))
    s_pts, s_nrm = points_of(sf.pcd), np.asarray((sf_alt or sf).pcd.normals)
    s_tree = cKDTree(s_pts)
    # hypotheses are refined and scored on real surface samples of the model with their own
    # normals (voxel centroids of a wall thinner than a voxel mix both faces); in a camera view
    # only the model side facing the camera is registered, so the two faces of a plate separate
    Mv = mf.pcd
    camera_view = opt.viewpoint is not None or orient_auto(Sd) == "viewpoint"
    if opt.surface_verify and keep_normals and M.has_normals():
        from cellctl.vision.features import uniform_keypoints as _uk

        Mv = M.select_by_index(_uk(M, 0.5 * v).tolist())
    m_pts, m_nrm = points_of(Mv), np.asarray(Mv.normals)
    vp_arr = np.asarray(vp, dtype=float)

    # free-space check (camera views): the nearest scene depth per viewing direction; a model
    # point facing the camera clearly in front of the surface the camera saw there is a
    # contradiction (the camera looked through it)
    depth_map = None
    if Mv is not mf.pcd and camera_view:
        ap_ = points_of(Sd_all) - vp_arr
        ok_ = ap_[:, 2] > 1e-6
        if ok_.sum() > 50:
            ap_ = ap_[ok_]
            depth_map = Q.DirectionDepth.build(ap_, 1.5 * v / float(np.median(ap_[:, 2])))

    def violations(q, facing):
        a = q[facing] - vp_arr
        a = a[a[:, 2] > 1e-6]
        if len(a) == 0:
            return 0
        hit, zmin = depth_map.lookup(depth_map.cells_of(a, depth_map.pix))
        return int(np.sum(hit & (a[:, 2] < zmin - 2.0 * v)))

    def score(T):
        # fraction of model points with a scene point within 1.5 voxels whose normal agrees,
        # less the fraction that would hide surfaces the camera saw
        q = m_pts @ T[:3, :3].T + T[:3, 3]
        d, j = s_tree.query(q, distance_upper_bound=1.5 * v)
        ok = np.isfinite(d)
        jj = np.minimum(j, len(s_pts) - 1)
        n_s = m_nrm @ T[:3, :3].T
        agree = np.sum(n_s * s_nrm[jj], axis=1) > 0.3
        f = float(np.mean(ok & agree))
        if depth_map is not None:
            facing = np.sum(n_s * (vp_arr - q), axis=1) > 0.0
            f -= violations(q, facing) / len(q)
        return f

    # the hypothesis ICP runs on the surface samples thinned to one voxel (the score keeps all)
    if Mv is not mf.pcd:
        from cellctl.vision.features import uniform_keypoints as _uk

        Mi = Mv.select_by_index(_uk(Mv, opt.verify_icp_spacing * v).tolist())
    else:
        Mi = Mv
    mi_pts, mi_nrm = points_of(Mi), np.asarray(Mi.normals)

    def facing_source(T):
        q = mi_pts @ T[:3, :3].T + T[:3, 3]
        f = np.sum((mi_nrm @ T[:3, :3].T) * (vp_arr - q), axis=1) > 0.0
        return Mi.select_by_index(np.flatnonzero(f).tolist()) if f.sum() >= 10 else Mi

    def refined(T0, its):
        if Mv is not mf.pcd and camera_view:
            r = refine_icp(facing_source(T0), sf.pcd, T0, 1.5 * v, method="point_to_plane", kernel=opt.kernel,
                           max_iterations=its // 2)
            r = refine_icp(facing_source(r.T), sf.pcd, r.T, 1.5 * v, method="point_to_plane", kernel=opt.kernel,
                           max_iterations=its - its // 2)
        else:
            r = refine_icp(Mi, sf.pcd, T0, 1.5 * v, method="point_to_plane", kernel=opt.kernel,
                           max_iterations=its)
        return (score(r.T), -r.rmse, r)

    checks: dict = {}

    def check(h):
        # refinement and score of a hypothesis, started on a worker thread
        if id(h) not in checks and np.all(np.isfinite(h.T)):
            checks[id(h)] = _submit(nth, refined, h.T, 30)

    # hypotheses
    t1 = time.perf_counter()
    hyps: list[Registration] = []
    ppf_hyps: list[Registration] = []
    use_ppf = opt.ppf_hypotheses > 0 and keep_normals and opt.coarse != "constellation"
    whole = None

    def cluster_sets():
        # segmentation-first: the object-sized Euclidean clusters of the plane-free scene
        from cellctl.vision.segment import euclidean_clusters

        sp = points_of(sf.pcd)
        n_min = max(10, int(0.05 * len(mf.pcd.points)))
        cands = [c for c in euclidean_clusters(sp, 2.0 * v, min_points=n_min)
                 if 0.25 * D <= np.linalg.norm(sp[c].max(0) - sp[c].min(0)) <= 3.0 * D]
        return cands if len(cands) > 1 or (cands and len(cands[0]) < 0.9 * len(sp)) else []

    def cluster_run(j, c, n_iter_c):
        sub = Features(pcd=sf.pcd.select_by_index(c.tolist()), fpfh=sf.fpfh[c], voxel=v)
        h = coarse_ransac(rf, sub, 1.5 * v, mutual=True, max_iterations=n_iter_c,
                          confidence=opt.ransac_confidence, seed=opt.seed + 101 + j)
        h.method = "ransac-cluster"
        return h

    ahead = None
    if opt.coarse in ("ransac", "ransac+fgr") and use_ppf:
        # the whole-scene RANSAC runs (Open3D, no Python lock held) beside the voting; with worker
        # threads the per-cluster runs follow on the same worker while the voting goes on (one
        # RANSAC at a time: Open3D's random generator is global), refined once the voting is
        # done; they are dropped unused when the whole-scene run confirms a voting pose
        def whole_runs():
            return [coarse_ransac(rf, sf, 1.5 * v, mutual=True, max_iterations=opt.ransac_iterations_with_ppf,
                                  confidence=opt.ransac_confidence, seed=opt.seed + k)
                    for k in range(opt.hypotheses_with_ppf)]

        if nth > 1 and sf_alt is None and opt.clusters_with_ppf > 0:
            from concurrent.futures import Future

            whole = Future()
            ahead = {"stop": threading.Event(), "hyps": []}

            def whole_then_clusters():
                try:
                    whole.set_result(whole_runs())
                except BaseException as e:
                    whole.set_exception(e)
                    raise
                for j, c in enumerate(cluster_sets()[: opt.clusters_with_ppf]):
                    if ahead["stop"].is_set():
                        break
                    ahead["hyps"].append(cluster_run(j, c, opt.cluster_iterations_with_ppf))
                return ahead["hyps"]

            ahead["future"] = _pool().submit(whole_then_clusters)
        else:
            whole = _submit(nth, whole_runs)
    if use_ppf:
        t_ppf = time.perf_counter()
        ppf_hyps = coarse_ppf(M, sf_alt or sf, v, D, top_k=opt.ppf_hypotheses, ref_step=opt.ppf_ref_step)
        tm["ppf"] = time.perf_counter() - t_ppf
        # every hypothesis is refined and scored on its own: the voting poses start on the free
        # worker now, while the whole-scene RANSAC run may still be going
        for h in ppf_hyps:
            check(h)
    if opt.coarse in ("ransac", "ransac+fgr"):
        n_runs = opt.hypotheses_with_ppf if use_ppf else opt.hypotheses
        n_clusters = opt.clusters_with_ppf if use_ppf else opt.clusters
        n_iter = opt.ransac_iterations_with_ppf if use_ppf else opt.ransac_iterations
        # a scan used as model: two whole-scene runs with different seeds that land on the same
        # pose with most of the model matched confirm it; the other hypothesis sources are skipped
        confirmed = False
        m_sample = points_of(mf.pcd)
        if whole is not None:
            hyps.extend(whole.result())
            # a complete model: the whole-scene run landing on the strongest voting pose (two
            # independent methods agree) makes the per-cluster runs unnecessary
            if (n_runs > 0 and opt.confirm_fitness > 0
                    and any(_mean_displacement(m_sample, h.T, hyps[0].T) <= 1.5 * v
                            for h in ppf_hyps[: max(1, opt.confirm_ppf_top)])):
                confirmed = True
            for h in hyps + ppf_hyps:
                check(h)
        else:
            for k in range(max(1, n_runs)):
                hyps.append(coarse_ransac(rf, sf, 1.5 * v, mutual=True, max_iterations=n_iter,
                                          confidence=opt.ransac_confidence, seed=opt.seed + k))
                if (k == 1 and opt.confirm_fitness > 0
                        and min(hyps[0].fitness, hyps[1].fitness) >= opt.confirm_fitness
                        and _mean_displacement(m_sample, hyps[0].T, hyps[1].T) <= 1.5 * v):
                    confirmed = True
                    break
            if not confirmed and confirmed_only and not keep_normals:
                # the dense model prepared meanwhile serves the finer search that follows
                if "fine" in early:
                    _cached(_FINE_MODELS, early["fine"][0], early["fine"][1].result)
                return None
            if not confirmed:
                for h in hyps:
                    check(h)
        tm["confirmed"] = float(confirmed)
        if sf_alt is not None and not confirmed:
            sf_alt.fpfh = fpfh(sf_alt.pcd, fr, max_nn=100)
            for k in range(n_runs if use_ppf else max(1, n_runs)):
                h = coarse_ransac(rf, sf_alt, 1.5 * v, mutual=True, max_iterations=n_iter,
                                  confidence=opt.ransac_confidence, seed=opt.seed + 50 + k)
                h.method = "ransac-visible"
                hyps.append(h)
                check(h)
        # segmentation-first: each object-sized Euclidean cluster of the plane-free scene is
        # matched on its own (far fewer wrong correspondences than the whole cluttered scene)
        if ahead is not None:
            if confirmed:
                ahead["stop"].set()
            else:
                for h in ahead["future"].result():
                    hyps.append(h)
                    check(h)
        elif n_clusters > 0 and not confirmed:
            for j, c in enumerate(cluster_sets()[:n_clusters]):
                h = cluster_run(j, c, opt.cluster_iterations_with_ppf if use_ppf else n_iter // 2)
                hyps.append(h)
                check(h)
    if ahead is not None:
        # a cluster run still going after a confirmation finishes before any other RANSAC can start
        ahead["future"].result()
    hyps.extend(ppf_hyps)
    if opt.coarse in ("fgr", "ransac+fgr"):
        hyps.append(coarse_fgr(mf, sf, 1.5 * v, seed=opt.seed))
    if opt.coarse == "constellation":
        from cellctl.vision.features import harris3d_keypoints

        kp_m = harris3d_keypoints(mf.pcd, 2.5 * v, rel_threshold=0.3, cluster_radius=2 * v, max_keypoints=20)
        kp_s = harris3d_keypoints(sf.pcd, 2.5 * v, rel_threshold=0.3, cluster_radius=2 * v, max_keypoints=12)
        hyps.extend(coarse_constellation(kp_m, kp_s, tolerance=1.5 * v, top_k=15, src_verify=mf.pcd,
                                         dst_verify=sf.pcd, verify_distance=1.5 * v, seed=opt.seed))
    if opt.coarse not in ("ransac", "fgr", "ransac+fgr", "constellation"):
        raise ValueError(f"unknown coarse method {opt.coarse!r}")
    tm["coarse"] = time.perf_counter() - t1
    # refine every hypothesis at the coarse scale; score by normal-consistent fitness, then RMSE
    t2 = time.perf_counter()
    for h in hyps:
        check(h)
    scored = [(*checks[id(h)].result(), h.method) for h in hyps if id(h) in checks]
    scored.sort(key=lambda s: (-round(s[0], 4), -s[1]))
    distinct: list = []
    for item in scored:
        if not any(_pose_close(item[2].T, d[2].T, 5.0, 0.05 * D) for d in distinct):
            distinct.append(item)
    if not distinct:
        raise ValueError("no registration hypothesis")
    # close contenders (score within ``rerank_ratio`` of the best) of a complete model are
    # re-ranked by score x sqrt(explained share of the scene points inside the model's box at
    # the pose, planes included): a pose that lays part of the model over clutter explains
    # as much surface but leaves the scene around it unexplained
    sa_pts = points_of(Sd_all)
    m_tree = cKDTree(m_pts) if Mv is not mf.pcd else None
    m_lo, m_hi = m_pts.min(0) - 0.75 * v, m_pts.max(0) + 0.75 * v

    def explained(T):
        q = (sa_pts - T[:3, 3]) @ T[:3, :3]
        inside = np.all((q >= m_lo) & (q <= m_hi), axis=1)
        if not inside.any():
            return 0.0
        dd, _ = m_tree.query(q[inside], distance_upper_bound=0.75 * v)
        return float(np.mean(np.isfinite(dd)))

    def rerank(items):
        if m_tree is None or len(items) < 2 or opt.rerank_ratio >= 1.0:
            return items
        top = items[0][0]
        close = [it for it in items if it[0] >= opt.rerank_ratio * top and top > 0]
        rest = items[len(close):]
        ex = _map(nth, explained, [it[2].T for it in close])
        keyed = [(round(it[0] * math.sqrt(e), 4), k, it) for k, (it, e) in enumerate(zip(close, ex))]
        keyed.sort(key=lambda t: (-t[0], t[1]))
        return [it for _, _, it in keyed] + rest

    distinct = rerank(distinct)
    # symmetry probes: the best pose turned 180 deg and +-90 deg about each principal axis;
    # a probe that fits better replaces the best, one that fits as well marks ambiguity
    c = m_pts.mean(0)
    _, axes = np.linalg.eigh(np.cov((m_pts - c).T))
    turns = []
    for ax in axes.T:
        for ang in (math.pi, math.pi / 2, -math.pi / 2):
            Rp = Rotation.from_rotvec(ax * ang).as_matrix()
            P = np.eye(4)
            P[:3, :3] = Rp
            P[:3, 3] = c - Rp @ c
            turns.append(distinct[0][2].T @ P)
            # a half turn of a part whose centroid lies off its mid-plane (a flange with a hub
            # seen from its flat side) puts the turned visible face a plate thickness away from the
            # surface seen, beyond the ICP's reach: the turn is also tried slid along the viewing
            # ray onto that surface (median depth offset of its camera-facing points)
            if ang == math.pi and depth_map is not None:
                Ts = _onto_seen_surface(turns[-1], m_pts, m_nrm, depth_map, vp_arr, v)
                if Ts is not None:
                    turns.append(Ts)
    # a turn that explains far less than the best before any refinement is no duplicate
    gate = _map(nth, score, turns)
    kept = [Tp for Tp, g in zip(turns, gate) if g >= opt.probe_gate * distinct[0][0]]
    probes = [(*r, "probe") for r in _map(nth, lambda Tp: refined(Tp, 20), kept)]
    tm["probes"] = float(len(probes))
    pool = sorted(distinct + probes, key=lambda s: (-round(s[0], 4), -s[1]))
    distinct = []
    for item in pool:
        if not any(_pose_close(item[2].T, d[2].T, 5.0, 0.05 * D) for d in distinct):
            distinct.append(item)
    distinct = rerank(distinct)
    candidates = [(d[2].T, d[0]) for d in distinct]
    tm["verify"] = time.perf_counter() - t2
    best = distinct[0][2]
    # fine stage: scene crop around the pose onto the dense model (model as ICP target), the
    # model restricted to the side facing the scene's normals (thin walls cannot flip sides)
    t3 = time.perf_counter()
    centre = best.T[:3, :3] @ np.asarray(M.get_axis_aligned_bounding_box().get_center()) + best.T[:3, 3]
    sp = points_of(S)
    near = np.flatnonzero(np.linalg.norm(sp - centre, axis=1) <= 0.6 * D + 3 * v)
    crop = S.select_by_index(near.tolist())
    res_s = resolution(crop) if len(near) > 1 else 0.0
    vf = opt.fine_voxel or max(D / 120.0, 0.7 * res_s)
    d_in = opt.inlier_distance or 1.5 * vf
    if fine_model is None:
        # kept in memory per model and fine voxel (the same model located again, or the retry)
        fkey = (_points_key(M), round(float(vf), 9), bool(keep_normals))
        fine_model = _cached(_FINE_MODELS, fkey, early["fine"][1].result if "fine" in early and early["fine"][0] == fkey
                             else lambda: prepare_fine_model(M, vf, has_normals=keep_normals))
    Mf = fine_model
    mf_pts, mf_nrm = points_of(Mf), np.asarray(Mf.normals)
    from scipy.spatial import cKDTree

    from cellctl.vision.features import uniform_keypoints

    # one KD-tree of the dense model serves every nearest-model-point query of the fine stage and
    # the quality figures (read only, shared with the worker threads)
    mf_tree = cKDTree(mf_pts)

    # a scan used as model: the dense model of the last ICP pass and the share of it one camera
    # sees (for the confidence) do not depend on the pose; prepared on a worker thread meanwhile
    final_model = view_full = None
    if not keep_normals and len(crop.points) >= 10 and opt.final_spacing > 0:
        final_model = _submit(nth, _final_model, M, mf_pts, mf_nrm, len(crop.points) > 8000, opt, mf_tree)
    if not keep_normals:
        view_full = early.get("view_full") or _submit(nth, Q.max_view_fraction, M)

    # thinning keeps real scan points (no voxel centroids, so no smoothing bias); the first two
    # ICP levels use a sparser subset
    crop_f = crop.select_by_index(uniform_keypoints(crop, vf).tolist()) if len(near) else crop
    T_ms = np.linalg.inv(best.T)
    # the ICP sources: the scene points within twice the first level's pairing distance of the
    # model surface at the coarse pose (farther ones cannot pair; clutter in the crop is left out)
    src_f = _near_surface(crop_f, mf_pts, T_ms, 3.0 * v, mf_tree) if len(near) else crop_f
    crop_c = src_f.select_by_index(uniform_keypoints(src_f, 2.5 * vf).tolist()) if len(near) else crop
    tm["fine_setup"] = time.perf_counter() - t3
    t_lv = time.perf_counter()
    for src, dist, its in ((crop_c, 1.5 * v, 20), (crop_c, 0.5 * v, 20), (src_f, max(2.0 * vf, 3 * d_in / 2), 30)):
        if len(src.points) < 3:
            break
        T_sm = np.linalg.inv(T_ms)
        q = mf_pts @ T_sm[:3, :3].T + T_sm[:3, 3]
        d, j = s_tree.query(q, distance_upper_bound=2.0 * v)
        jj = np.minimum(j, len(s_pts) - 1)
        facing = np.isfinite(d) & (np.sum((mf_nrm @ T_sm[:3, :3].T) * s_nrm[jj], axis=1) > 0.0)
        target = Mf.select_by_index(np.flatnonzero(facing).tolist()) if facing.sum() >= 10 else Mf
        r = refine_icp(src, target, T_ms, dist, method=opt.icp_method, kernel=opt.kernel,
                       max_iterations=its, relative_rmse=1e-6)
        T_ms = r.T
    tm["fine_levels"] = time.perf_counter() - t_lv
    # near-revolution parts (two equal principal extents: flanges, pins, wheels): the coarse
    # voxel cannot see holes or notches, so the rotation about that axis is searched again at
    # the fine scale in 15 deg steps, scored by the fraction of scene points the model explains
    ev, evec = np.linalg.eigh(np.cov((mf_pts - mf_pts.mean(0)).T))
    ratios = [(ev[1] / ev[0], 0), (ev[2] / ev[1], 2)]
    sym_axes = [evec[:, 2 if k == 0 else 0] for q, k in ratios if q < 1.15]
    fine_sym = None
    t_rev = time.perf_counter()
    if sym_axes and len(crop_f.points) >= 10:
        ax = sym_axes[0]
        c_m = _revolution_centre(mf_pts, ax)
        T_sm = np.linalg.inv(T_ms)
        q = mf_pts @ T_sm[:3, :3].T + T_sm[:3, 3]
        d, j = s_tree.query(q, distance_upper_bound=2.0 * v)
        jj = np.minimum(j, len(s_pts) - 1)
        facing = np.isfinite(d) & (np.sum((mf_nrm @ T_sm[:3, :3].T) * s_nrm[jj], axis=1) > 0.0)
        target = Mf.select_by_index(np.flatnonzero(facing).tolist()) if facing.sum() >= 10 else Mf
        dist = max(2.0 * vf, 1.5 * d_in)
        # every 5 deg step scored against one KD-tree of the model side (no ICP), the best
        # distinct steps refined by ICP and scored again
        from scipy.spatial import cKDTree

        # the steps are screened against the whole model (a side selected at the current pose
        # would favour it); the refined candidates are ranked both ways: the share of scene
        # points the model explains plus the share of the model's camera-facing points the
        # scene supports (a tooth or notch turned onto a gap loses the second)
        full_tree = mf_tree
        c_pts, f_pts = points_of(crop_c), points_of(src_f)
        f_tree = cKDTree(f_pts)

        def inlier_frac(T_, pts):
            dd, _ = full_tree.query(pts @ T_[:3, :3].T + T_[:3, 3], distance_upper_bound=d_in)
            return float(np.mean(np.isfinite(dd)))

        def facing_mask(T_ms_):
            if not camera_view:
                return np.ones(len(mf_pts), dtype=bool)
            T_sm_ = np.linalg.inv(T_ms_)
            q_ = mf_pts @ T_sm_[:3, :3].T + T_sm_[:3, 3]
            return np.sum((mf_nrm @ T_sm_[:3, :3].T) * (vp_arr - q_), axis=1) > 0.0

        def facing_target(T_ms_):
            f_ = facing_mask(T_ms_)
            return Mf.select_by_index(np.flatnonzero(f_).tolist()) if f_.sum() >= 10 else Mf

        def model_support(T_ms_):
            f_ = facing_mask(T_ms_)
            if not f_.any():
                return 0.0
            T_sm_ = np.linalg.inv(T_ms_)
            dd, _ = f_tree.query(mf_pts[f_] @ T_sm_[:3, :3].T + T_sm_[:3, 3], distance_upper_bound=d_in)
            return float(np.mean(np.isfinite(dd)))

        # fine free-space check (camera views): the nearest scene depth per pixel of about one
        # fine voxel; a camera-facing model point clearly in front of it (the camera saw past
        # it) counts against the candidate, e.g. a key or tooth turned onto a surface seen bare
        fine_depth = None
        if camera_view and len(crop.points) > 50:
            a_ = points_of(crop) - vp_arr
            a_ = a_[a_[:, 2] > 1e-6]
            if len(a_) > 50:
                fine_depth = Q.DirectionDepth.build(a_, vf / float(np.median(a_[:, 2])))

        def violation_frac(T_ms_):
            if fine_depth is None:
                return 0.0
            f_ = facing_mask(T_ms_)
            T_sm_ = np.linalg.inv(T_ms_)
            q_ = mf_pts[f_] @ T_sm_[:3, :3].T + T_sm_[:3, 3] - vp_arr
            q_ = q_[q_[:, 2] > 1e-6]
            if len(q_) == 0:
                return 0.0
            hit_, zmin_ = fine_depth.lookup(fine_depth.cells_of(q_, fine_depth.pix))
            return float(np.sum(hit_ & (q_[:, 2] < zmin_ - 2.0 * d_in))) / len(q_)

        def step_T(deg, base):
            Rp = Rotation.from_rotvec(ax * math.radians(deg)).as_matrix()
            P = np.eye(4)
            P[:3, :3] = Rp
            P[:3, 3] = c_m - Rp @ c_m
            return np.linalg.inv(P) @ base

        def search(base, tag, fr72=None):
            if fr72 is None:
                fr72 = _map(nth, lambda k: inlier_frac(step_T(5.0 * k, base), c_pts), range(72))
            steps = [(f72, k) for k, f72 in enumerate(fr72)]
            steps.sort(key=lambda t: (-round(t[0], 4), t[1]))
            # at least the 6 best distinct steps, up to 12 while they score within 85 % of the best
            picked: list = []
            for f0, k in steps:
                if len(picked) >= 6 and f0 < 0.85 * steps[0][0]:
                    break
                if all(min(abs(k - j), 72 - abs(k - j)) > 2 for _, j in picked):
                    picked.append((f0, k))
                if len(picked) >= 12:
                    break

            def try_step(k):
                T0_ = step_T(5.0 * k, base)
                r = refine_icp(crop_c, facing_target(T0_), T0_, dist, method=opt.icp_method,
                               kernel=opt.kernel, max_iterations=10, relative_rmse=1e-6)
                return (round(inlier_frac(r.T, f_pts) + model_support(r.T) - violation_frac(r.T), 4),
                        -r.rmse, tag + k, r.T)

            return _map(nth, try_step, [k for _, k in picked])

        # the current pose's 72 steps are screened first; when no step more than 10 deg away
        # from it screens within ``revolution_settle`` of the best near step (a part that is not
        # rotationally symmetric about the axis, e.g. an L-bracket with two equal extents), no turn
        # can win and the step tries are skipped; the flip test's trigger is checked first
        fr0 = _map(nth, lambda k: inlier_frac(step_T(5.0 * k, T_ms), c_pts), range(72))
        near0 = max(f for k, f in enumerate(fr0) if min(k, 72 - k) <= 2)
        far0 = max(f for k, f in enumerate(fr0) if min(k, 72 - k) > 2)
        settled = bool(opt.revolution_settle > 0 and near0 > 0 and far0 < opt.revolution_settle * near0
                       and (fine_depth is None or opt.flip_violation <= 0
                            or violation_frac(T_ms) <= opt.flip_violation))
        if settled:
            T_ms = refine_icp(src_f, facing_target(T_ms), T_ms, dist, method=opt.icp_method,
                              kernel=opt.kernel, max_iterations=20, relative_rmse=1e-6).T
            fine_sym = {"axis": ax.tolist(), "best_step_deg": 0, "flipped": False, "flip_tested": False,
                        "equal_steps": 1, "settled": True, "far_ratio": round(far0 / near0, 4)}
        else:
            tries = search(T_ms, 0, fr0)
            tries.sort(key=lambda t: (-t[0], -t[1], t[2]))
            # flip test (camera views): when the winner would hide surfaces the camera saw (a flange
            # kept upside down, its hub in front of the plate face seen), the pose turned 180 deg about
            # an in-plane axis, slid along the axis to where it fits the scene best (the turn swaps
            # the faces of a plate about a mid-plane that is not known) and pulled in by the coarse
            # ICP levels, is searched the same way; the better candidate by the same criterion wins
            flipped = flip_tested = False
            if fine_depth is not None and opt.flip_violation > 0 and violation_frac(tries[0][3]) > opt.flip_violation:
                flip_tested = True
                u = np.cross(ax, [1.0, 0.0, 0.0])
                if np.linalg.norm(u) < 0.1:
                    u = np.cross(ax, [0.0, 1.0, 0.0])
                Rf = Rotation.from_rotvec(u / np.linalg.norm(u) * math.pi).as_matrix()
                P = np.eye(4)
                P[:3, :3] = Rf
                P[:3, 3] = c_m - Rf @ c_m
                T_fm = np.linalg.inv(P) @ tries[0][3]
                h = mf_pts @ ax
                span = float(h.max() - h.min())
                step = max(vf, span / 30.0)

                def slid(s_):
                    Tt = np.eye(4)
                    Tt[:3, 3] = -s_ * ax
                    return Tt @ T_fm

                offs = np.arange(-span, span + 0.5 * step, step)
                def slid_fit(s_):
                    T_ = slid(s_)
                    return round(inlier_frac(T_, c_pts) + model_support(T_) - violation_frac(T_), 4)

                fit = _map(nth, slid_fit, offs)
                T_fm = slid(offs[int(np.argmax(fit))])
                for dist_f in (1.5 * v, 0.5 * v):
                    T_fm = refine_icp(crop_c, facing_target(T_fm), T_fm, dist_f, method=opt.icp_method,
                                      kernel=opt.kernel, max_iterations=20, relative_rmse=1e-6).T
                tries_f = search(T_fm, 1000)
                tries = sorted(tries + tries_f, key=lambda t: (-t[0], -t[1], t[2]))
                flipped = tries[0][2] >= 1000
            T_ms = refine_icp(src_f, facing_target(tries[0][3]), tries[0][3], dist, method=opt.icp_method,
                              kernel=opt.kernel, max_iterations=20, relative_rmse=1e-6).T
            fine_sym = {"axis": ax.tolist(), "best_step_deg": 5 * (tries[0][2] % 1000), "flipped": flipped, "flip_tested": flip_tested,
                        "equal_steps": sum(1 for t in tries if t[0] >= 0.99 * tries[0][0])}
            if fine_sym["equal_steps"] > 1:
                candidates = candidates + [(np.linalg.inv(t[3]), distinct[0][0]) for t in tries[1:]
                                           if t[0] >= 0.99 * tries[0][0]]
    tm["fine_revolution"] = time.perf_counter() - t_rev
    if not keep_normals and len(crop.points) >= 10 and opt.final_spacing > 0:
        # a scan used as model: one last point-to-plane pass at full resolution on both sides
        # (a model cut out of the scene then lands on the very same points)
        # (both sides thinned to ``final_spacing`` scan spacings: point-to-plane keeps the
        # accuracy at a fraction of the cost)
        from cellctl.vision.features import uniform_keypoints as _uk

        t_fp = time.perf_counter()
        res_m, Mfull = final_model.result()
        d_final = max(2.0 * max(res_s, res_m), 0.5 * d_in)
        # only scene points near the model surface can pair in this last pass (clutter and the
        # part of the scan the model does not cover are left out before thinning)
        src_full = _near_surface(crop, mf_pts, T_ms, 3.0 * d_final + vf, mf_tree)
        if opt.final_spacing > 1.0 and len(crop.points) > 8000:
            src_full = src_full.select_by_index(_uk(src_full, opt.final_spacing * res_s).tolist())
        tm["final_prep"] = time.perf_counter() - t_fp
        r = refine_icp(src_full, Mfull, T_ms, d_final, method="point_to_plane",
                       kernel=opt.kernel, max_iterations=20, relative_rmse=1e-6)
        if r.fitness > 0:
            T_ms = r.T
    T = np.linalg.inv(T_ms)
    tm["fine"] = time.perf_counter() - t3
    # quality
    t4 = time.perf_counter()
    # the free-space share ``locate`` applies to a complete model in a camera view, started now
    # on a worker thread (it needs only the final pose)
    pending = {}
    if keep_normals and opt.free_space_scale > 0 and (opt.viewpoint is not None or orient_auto(S) == "viewpoint"):
        pending["free_space"] = _submit(nth, lambda: Q.free_space_violation(
            points_of(M), np.asarray(M.normals), S, T, 2.0 * d_in, pixel=max(2.0 * vf, 2.0 * res_s),
            viewpoint=opt.viewpoint if opt.viewpoint is not None else (0, 0, 0)))
    # the slide test (the largest of the quality figures: six shifted copies of the dense model
    # against the scene) needs only the final pose too; it runs on the other worker meanwhile
    slide = _submit(nth, Q.slide_ratio, Mf, S, T, d_in, Q.SLIDE_SHIFT_REL * D)
    # RMSE of the scene points near the model to the model (one KD-tree query: the same digits
    # on every run, unlike a multi-threaded sum)
    rmse = math.inf
    if len(crop_f.points):
        from scipy.spatial import cKDTree

        dd, _ = mf_tree.query(points_of(crop_f) @ T_ms[:3, :3].T + T_ms[:3, 3], distance_upper_bound=d_in)
        dd = dd[np.isfinite(dd)]
        rmse = float(np.sqrt(np.mean(dd ** 2))) if len(dd) else math.inf
    crop = crop_f
    alts = [{"T": d[2].T, "fitness": d[0], "rmse": -d[1], "method": d[3]} for d in distinct[:5]]
    qual = Q.assess(Mf, crop if len(near) else S, T, d_in, candidates=candidates,
                    model_is_complete=keep_normals, min_distance=0.05 * D, slide_scene=S, diameter=D,
                    full=None if keep_normals else float(np.clip(0.9 * view_full.result(), 0.45, 0.8)),
                    slide=slide.result(), model_tree=mf_tree)
    tm["quality"] = time.perf_counter() - t4
    tm["total"] = time.perf_counter() - t0
    info = {"voxel": v, "fine_voxel": vf, "scene_spacing": res_s, "diameter": D, "planes_removed": planes_removed,
            "scene_coarse_points": len(sf.pcd.points), "model_coarse_points": len(mf.pcd.points),
            "hypotheses": len(hyps), "coarse_method": distinct[0][3], "revolution_search": fine_sym,
            "all_round_scene": sf_alt is not None, "support_planes": support_planes}
    return LocateResult(T_scene_model=T, fitness=qual["fitness"], rmse=rmse, inlier_distance=d_in, quality=qual,
                        alternatives=alts, timings=tm, info=info, pending=pending)
