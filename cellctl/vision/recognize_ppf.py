"""Point-pair-feature (Drost-style) model table and vectorized Hough voting for recognition.

Features are made invariant to the sign of the normals (each model reference point is stored
with both normal signs), so models and scenes whose normals are oriented differently (a cloud
model cut from another view, a scene whose viewpoint is unknown) still match.
All lengths are metres, angles radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def align_to_x(n: np.ndarray) -> np.ndarray:
    """Rotations (N x 3 x 3) that take each unit vector of ``n`` (N x 3) onto +x."""
    n = np.asarray(n, dtype=np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    # axis = n x e_x = (0, n_z, -n_y); Rodrigues with cos = n_x, sin = |axis|
    ax = np.stack([np.zeros(len(n)), n[:, 2], -n[:, 1]], axis=1)
    s = np.linalg.norm(ax, axis=1)
    c = n[:, 0]
    k = ax / np.maximum(s, 1e-12)[:, None]
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    R = np.eye(3)[None] + s[:, None, None] * K + (1 - c)[:, None, None] * (K @ K)
    flip = (s < 1e-9) & (c < 0)          # n = -x: half turn about z
    R[flip] = np.diag([-1.0, -1.0, 1.0])
    R[(s < 1e-9) & (c >= 0)] = np.eye(3)
    return R


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0] = 1
    R[:, 1, 1], R[:, 1, 2] = c, -s
    R[:, 2, 1], R[:, 2, 2] = s, c
    return R


@dataclass
class PPFModel:
    """Hash table of the model's point pairs: sorted keys with (signed reference, alpha)."""

    points: np.ndarray        # M x 3 sampled model points (metres)
    normals: np.ndarray       # M x 3
    dist_step: float          # metres
    angle_bins: int           # bins over [0, pi/2] for each angle feature
    alpha_bins: int           # bins over [0, 2 pi) for the rotation about the normal
    diameter: float
    keys: np.ndarray          # sorted pair keys
    ref: np.ndarray           # signed model reference index (2 * i + sign_bit) per entry
    alpha: np.ndarray         # alpha_m per entry (radians)
    R_ref: np.ndarray         # alignment rotations of the (signed) references
    signed: bool = False      # True: normals consistently oriented, features over [0, pi]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two N x 3 arrays, summed x, y, z in that order (the order of
    ``einsum("ij,ij->i")``); fastest when the arrays are transposed views of 3 x N ones."""
    r = a[:, 0] * b[:, 0]
    r += a[:, 1] * b[:, 1]
    r += a[:, 2] * b[:, 2]
    return r


def _keys(d: np.ndarray, n_r: np.ndarray, n_i: np.ndarray, dist_step: float, angle_bins: int,
          signed: bool = False):
    """Hash keys of point pairs: (distance bin, three angle bins), int32 when every key fits in
    it, else int64. ``d`` (N x 3) runs from the reference point to the paired one (metres),
    ``n_r`` / ``n_i`` their unit normals."""
    dist = np.sqrt(_dot(d, d))
    inv = 1.0 / np.maximum(dist, 1e-12)
    f2 = _dot(n_r, d)
    f2 *= inv
    f3 = _dot(n_i, d)
    f3 *= inv
    f4 = _dot(n_r, n_i)
    if signed:
        lo, q = -1.0, angle_bins / np.pi
    else:
        f2, f3, f4 = np.abs(f2), np.abs(f3), np.abs(f4)
        lo, q = 0.0, angle_bins / (np.pi / 2)
    top = float(dist.max()) / dist_step + 1 if len(dist) else 0.0
    kind = np.int32 if top * angle_bins ** 3 < 2 ** 31 - 1 else np.int64
    key = (dist / dist_step).astype(kind)
    for f in (f2, f3, f4):
        np.clip(f, lo, 1, out=f)
        a = np.arccos(f, out=f)
        a *= q
        key *= angle_bins
        key += np.minimum(a.astype(kind), angle_bins - 1)
    return key


def _alpha(R_ref: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Angle of d (rotated by R_ref, N x 3 x 3 or its rows 1-2 as N x 2 x 3) about x, in [-pi, pi]."""
    p = np.einsum("nij,nj->ni", R_ref if R_ref.shape[1] == 2 else R_ref[:, 1:3, :], d)
    return np.arctan2(p[:, 1], p[:, 0])


def build_model(points: np.ndarray, normals: np.ndarray, *, dist_step: float,
                angle_bins: int | None = None, alpha_bins: int = 30, signed: bool = False) -> PPFModel:
    """PPF table of all ordered pairs of the sampled model (points/normals M x 3, metres).

    ``signed``: the normals of model and scene are oriented consistently (outward / towards the
    camera); angle features then span [0, pi] (default 30 bins). Otherwise the features use
    |cos| over [0, pi/2] (15 bins) and every reference is stored with both normal signs."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    angle_bins = angle_bins or (30 if signed else 15)
    M = len(P)
    i, j = np.nonzero(~np.eye(M, dtype=bool))
    d = P[j] - P[i]
    key = _keys(d, N[i], N[j], dist_step, angle_bins, signed)
    R_pos = align_to_x(N)
    a_pos = _alpha(R_pos[i], d)
    if signed:
        R_ref, keys, ref, alpha = R_pos, key, i, a_pos
    else:
        R_neg = align_to_x(-N)
        R_ref = np.empty((2 * M, 3, 3))
        R_ref[0::2], R_ref[1::2] = R_pos, R_neg
        a_neg = _alpha(R_neg[i], d)
        keys = np.concatenate([key, key])
        ref = np.concatenate([2 * i, 2 * i + 1])
        alpha = np.concatenate([a_pos, a_neg])
    order = np.argsort(keys, kind="stable")
    diam = float(np.sqrt((d ** 2).sum(1).max())) if len(d) else 0.0
    return PPFModel(P, N, dist_step, angle_bins, alpha_bins, diam, keys[order], ref[order],
                    alpha[order], R_ref, signed)


def vote(model: PPFModel, scene_pts: np.ndarray, scene_nrm: np.ndarray, ref_idx: np.ndarray, *,
         tree: cKDTree | None = None, peaks_per_ref: int = 2, max_pairs: int = 3_000_000,
         max_bucket: int = 30, max_chunk: int = 8):
    """Hough voting over (model reference, alpha) for each scene reference point.

    Returns (R, t, votes): candidate poses (K x 3 x 3, K x 3, p_scene = R p_model + t) and their
    vote counts. ``ref_idx`` indexes the scene reference points; each pairs with every scene point
    within the model diameter. Buckets with more than ``max_bucket`` model entries (flat areas)
    are subsampled so that they do not drown the vote."""
    S = np.asarray(scene_pts, dtype=np.float64)
    Ns = np.asarray(scene_nrm, dtype=np.float64)
    Ns = Ns / np.maximum(np.linalg.norm(Ns, axis=1, keepdims=True), 1e-12)
    tree = tree or cKDTree(S)
    n_ref_signed = len(model.R_ref)
    A = model.alpha_bins
    cells = n_ref_signed * A
    R_s_all = align_to_x(Ns[ref_idx])
    # all (reference, neighbour) pairs within the model diameter in one call, grouped by reference
    pairs = cKDTree(S[ref_idx]).sparse_distance_matrix(tree, model.diameter, output_type="ndarray")
    # stable order by reference (a radix sort on 16-bit indices)
    order = np.argsort(pairs["i"].astype(np.int16 if len(ref_idx) < 32768 else np.int64), kind="stable")
    counts = np.bincount(pairs["i"], minlength=len(ref_idx)).astype(np.int64)
    # per-pair features of every pair at once, in float32 (bins of millimetres and degrees)
    idx_t = np.int32 if len(S) < 2 ** 31 else np.int64
    pi_all = pairs["i"].astype(idx_t)[order]
    nb_all = pairs["j"].astype(idx_t)[order]
    r_all = ref_idx[pi_all]
    # coordinates as 3 x N rows, so that the per-pair columns are contiguous
    S32, N32 = np.ascontiguousarray(S.T, dtype=np.float32), np.ascontiguousarray(Ns.T, dtype=np.float32)
    keep = nb_all != r_all
    pi_all, nb_all = pi_all[keep], nb_all[keep]
    del r_all, keep
    # the reference's own values repeated over its run of pairs (the pairs are ordered by reference)
    runs = np.bincount(pi_all, minlength=len(ref_idx))
    d_all = S32[:, nb_all]
    d_all -= np.repeat(S32[:, ref_idx], runs, axis=1)
    key_all = _keys(d_all.T, np.repeat(N32[:, ref_idx], runs, axis=1).T, N32[:, nb_all].T, model.dist_step,
                    model.angle_bins, model.signed)
    lut = _lookup(model)
    ucount = lut["count"]
    n_keys = len(ucount)
    hit = key_all < n_keys
    hit[hit] = ucount[key_all[hit]] > 0
    pi_all, d_all, key_all = pi_all[hit], d_all[:, hit], key_all[hit]
    # alpha of each pair (see _alpha), from the rows 1-2 of its reference's alignment as 6 x N
    g = np.ascontiguousarray(R_s_all[:, 1:3, :].reshape(len(ref_idx), 6).T, dtype=np.float32)[:, pi_all]
    p = [_dot(g[3 * k:3 * k + 3].T, d_all.T) for k in (0, 1)]
    a_all = np.arctan2(p[1], p[0])
    del d_all, g, p
    # the kept pairs of each reference: [kept_off[r], kept_off[r + 1])
    kept_off = np.concatenate([[0], np.cumsum(np.bincount(pi_all, minlength=len(ref_idx)))])
    out_R, out_t, out_v = [], [], []
    cstart, ccount, cweight, ref_a, alpha32 = _capped(model, max_bucket)
    # both per-entry values in one record per entry: one gather per match instead of two
    codes = _capped_records(model, max_bucket)
    a_scale = np.float32(A / (2 * np.pi))
    mod_a = (np.arange(-A, A + 1) % A).astype(np.int32)
    stats_total = [0]
    start = 0
    while start < len(ref_idx):
        # chunk the references so the pair count and accumulator stay bounded
        stop = start + 1
        tot = counts[start]
        while stop < len(ref_idx) and tot + counts[stop] < max_pairs // 8 and (stop - start) < max_chunk:
            tot += counts[stop]
            stop += 1
        sl = slice(kept_off[start], kept_off[stop])
        loc, pos, a_s = pi_all[sl] - start, key_all[sl], a_all[sl]
        cnt = ccount[pos]
        total = int(cnt.sum())
        stats_total[0] += total
        if total > max_pairs:
            # too many matches: keep a random subset of scene pairs
            rng = np.random.default_rng(start)
            sel = rng.random(len(cnt)) < max_pairs / total
            loc, a_s, pos, cnt = loc[sel], a_s[sel], pos[sel], cnt[sel]
            total = int(cnt.sum())
        if total:
            # per-match arrays by np.repeat of the per-pair ones (cheaper than gathers by index)
            entry = np.repeat((cstart[pos] - (np.cumsum(cnt) - cnt)).astype(np.int32), cnt)
            entry += np.arange(total, dtype=np.int32)
            x = np.repeat(a_s, cnt)
            rec = codes[entry]
            x -= rec["alpha"]
            x *= a_scale
            ab = np.floor(x, out=x).astype(np.int32)
            # ab is in [-A, A] (both angles in [-pi, pi]): ab % A by a lookup, cheaper than the division
            ab += A
            ab = mod_a.take(ab)
            ab += rec["ref_a"]
            del rec
            ab += np.repeat((loc * cells).astype(np.int32), cnt)
            wm = cweight[pos]
            w = np.repeat(wm, cnt) if (wm < 1.0).any() else None
            acc = np.bincount(ab, weights=w, minlength=(stop - start) * cells).reshape(stop - start, cells)
            if peaks_per_ref == 1:
                top = acc.argmax(axis=1)[:, None]
            else:
                top = np.argpartition(-acc, peaks_per_ref - 1, axis=1)[:, :peaks_per_ref]
            rows = np.repeat(np.arange(stop - start), top.shape[1])
            flat = top.ravel()
            v = acc[rows, flat]
            ok = v > 0
            rows, flat, v = rows[ok], flat[ok], v[ok]
            m_ref = flat // A
            alpha = (flat % A + 0.5) * (2 * np.pi / A)
            R_s = R_s_all[start:stop][rows]
            R_m = model.R_ref[m_ref]
            R = np.transpose(R_s, (0, 2, 1)) @ _rot_x(alpha) @ R_m
            p_m = model.points[m_ref if model.signed else m_ref // 2]
            p_s = S[ref_idx[start:stop][rows]]
            t = p_s - np.einsum("nij,nj->ni", R, p_m)
            out_R.append(R)
            out_t.append(t)
            out_v.append(v)
        start = stop
    vote.last_matches = stats_total[0]
    if not out_R:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(out_R), np.concatenate(out_t), np.concatenate(out_v)


def prepare_votes(model: PPFModel, max_bucket: int = 30) -> PPFModel:
    """Build the bucket index ``vote`` uses for ``model`` (done on the first vote otherwise)."""
    _capped(model, max_bucket)
    _capped_records(model, max_bucket)
    return model


def _lookup(model: PPFModel) -> dict:
    """Dense bucket table of a PPF model (start and count per key) and per-entry vote codes,
    built once per model."""
    lut = getattr(model, "_lut", None)
    if lut is None:
        n_keys = int(model.keys.max()) + 1 if len(model.keys) else 1
        ukeys, ustart, ucount = np.unique(model.keys, return_index=True, return_counts=True)
        start = np.zeros(n_keys, dtype=np.int64)
        count = np.zeros(n_keys, dtype=np.int64)
        start[ukeys], count[ukeys] = ustart, ucount
        lut = {"start": start, "count": count,
               "ref_a": (model.ref * model.alpha_bins).astype(np.int32),
               "alpha": model.alpha.astype(np.float32)}
        model._lut = lut
    return lut


def _capped(model: PPFModel, max_bucket: int):
    """The model entries voted per key: at most ``max_bucket`` per bucket, spread evenly over a
    crowded bucket, stored contiguously; with the per-key start, count and down-weighting
    (built once per model and cap)."""
    cache = model.__dict__.setdefault("_capped_cache", {})
    if max_bucket not in cache:
        lut = _lookup(model)
        count, start = lut["count"], lut["start"]
        cnt = np.minimum(count, max_bucket)
        stride = np.maximum(count // np.maximum(cnt, 1), 1)
        total = int(cnt.sum())
        offs = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        chosen = np.repeat(start, cnt) + offs * np.repeat(stride, cnt)
        cstart = (np.cumsum(cnt) - cnt).astype(np.int64)
        weight = 1.0 / np.maximum(count / np.maximum(cnt, 1), 1.0)
        cache[max_bucket] = (cstart, cnt, weight, lut["ref_a"][chosen], lut["alpha"][chosen])
    return cache[max_bucket]


def _capped_records(model: PPFModel, max_bucket: int) -> np.ndarray:
    """``_capped``'s per-entry alpha (float32) and vote code (int32) as one record array (built
    once per model and cap): the vote gathers both with one index pass."""
    cache = model.__dict__.setdefault("_capped_rec", {})
    if max_bucket not in cache:
        _, _, _, ref_a, alpha32 = _capped(model, max_bucket)
        rec = np.empty(len(ref_a), dtype=[("alpha", np.float32), ("ref_a", np.int32)])
        rec["alpha"], rec["ref_a"] = alpha32, ref_a
        cache[max_bucket] = rec
    return cache[max_bucket]


def cluster_poses(R: np.ndarray, t: np.ndarray, votes: np.ndarray, centre: np.ndarray, *,
                  dist_thresh: float, angle_thresh: float, max_clusters: int = 50):
    """Greedy pose clustering (Drost): poses whose transformed model centre lie within
    ``dist_thresh`` metres and whose rotations differ by less than ``angle_thresh`` radians join.

    Returns a list of (R, t, score) sorted by score, the pose of the strongest member refined by
    averaging the members' centres and quaternion-free rotation averaging (SVD of the sum)."""
    if len(votes) == 0:
        return []
    order = np.argsort(-votes, kind="stable")[: 20 * max_clusters + 2000]
    c_all = np.einsum("nij,j->ni", R, centre) + t
    cos_thr = np.cos(angle_thresh)
    # representatives in preallocated arrays (the first n_rep rows are filled)
    rep_R = np.empty((len(order), 3, 3))
    rep_c = np.empty((len(order), 3))
    members: list[list[int]] = []
    score: list[float] = []
    n_rep = 0
    for k in order:
        if n_rep:
            dc = np.linalg.norm(rep_c[:n_rep] - c_all[k], axis=1)
            near = np.flatnonzero(dc < dist_thresh)
            if len(near):
                # trace(Ra^T Rb) = 1 + 2 cos(angle)
                tr = np.einsum("nij,ij->n", rep_R[near], R[k])
                ok = near[(tr - 1) / 2 > cos_thr]
                if len(ok):
                    j = int(ok[np.argmin(dc[ok])])
                    members[j].append(k)
                    score[j] += float(votes[k])
                    continue
        rep_R[n_rep], rep_c[n_rep] = R[k], c_all[k]
        n_rep += 1
        members.append([k])
        score.append(float(votes[k]))
    out = []
    for j in np.argsort(-np.asarray(score))[:max_clusters]:
        mem = np.asarray(members[j])
        w = votes[mem]
        U, _, Vt = np.linalg.svd((w[:, None, None] * R[mem]).sum(0))
        Ra = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
        ca = (w[:, None] * c_all[mem]).sum(0) / w.sum()
        out.append((Ra, ca - Ra @ centre, float(score[j])))
    return out
