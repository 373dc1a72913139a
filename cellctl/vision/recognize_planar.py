"""Hypotheses for a part seen face-on: a large planar face of the model laid on a planar patch of
the scene.

Point-pair features of two points on one plane are all alike (the normals are parallel, only the
distance differs), so a plate seen face-on, its other walls edge-on or hidden, gives the PPF vote
no peak at its pose: every reference point on the face votes for some model point on some flat
face. The face itself is a strong cue: a connected planar patch of the search set with the size
and outline of a model face fixes the face normal (the patch's, towards the camera), the offset
along it (the patch's plane) and, up to a half turn, the turn in the plane (the patch's
principal axes against the face's; faces without a principal direction, such as a hexagon or a
disc, are not used). Per model, the planar faces of a mesh model (outward normals)
are found once on the dense sample; per scene, the planar patches of the search set are grown
over neighbours with agreeing normals and tangent planes. A patch matches a face when its area
and its extents along its principal axes are those of the face (within tolerances: a face-on
plate, nearly all of it seen); each match gives the two poses that lay the face's principal axes
on the patch's, both ways round, the face's centroid on the patch's.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


_ELONG = 1.25   # least ratio of a face's in-plane variances: its principal axes give the turn


def _components(P: np.ndarray, N: np.ndarray, radius: float, cos_max: float, off: float):
    """Connected components of the points ``P`` (normals ``N``) over neighbour pairs within
    ``radius`` whose normals agree (cosine above ``cos_max``) and each lying within ``off`` of
    the other's tangent plane. Returns the label per point."""
    pairs = cKDTree(P).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(len(P))
    i, j = pairs[:, 0], pairs[:, 1]
    d = P[j] - P[i]
    ok = ((N[i] * N[j]).sum(1) > cos_max) & (np.abs((d * N[i]).sum(1)) < off) & (np.abs((d * N[j]).sum(1)) < off)
    i, j = i[ok], j[ok]
    g = coo_matrix((np.ones(len(i), dtype=np.int8), (i, j)), shape=(len(P), len(P)))
    return connected_components(g, directed=False)[1]


def _frame(Q: np.ndarray, n_hint: np.ndarray):
    """Centroid, in-plane principal axes (e1 along the larger spread), unit normal (towards
    ``n_hint``), the 2D coordinates, the rms distance to the plane of the points ``Q`` and the
    ratio of the two in-plane variances (1 for a face without a principal direction)."""
    c = Q.mean(0)
    w, V = np.linalg.eigh(np.cov((Q - c).T))
    n = V[:, 0] * (1.0 if V[:, 0] @ n_hint >= 0 else -1.0)
    e1 = V[:, 2]
    e2 = np.cross(n, e1)
    uv = (Q - c) @ np.stack([e1, e2], 1)
    return c, e1, e2, n, uv, float(np.sqrt(max(w[0], 0.0))), float(w[2] / max(w[1], 1e-18))


def _area(uv: np.ndarray, cell: float) -> float:
    """Area covered by the 2D points ``uv`` on a grid of ``cell``."""
    k = np.floor(uv / cell).astype(np.int64)
    return len(np.unique(k[:, 0] * 1_000_003 + k[:, 1])) * cell * cell


def _extent(uv: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(uv, [1, 99], axis=0)
    return hi - lo


def model_faces(model, max_faces: int = 8) -> list:
    """The large planar faces of a mesh model (cached): per face (centroid, e1, e2, outward
    normal, extents along e1/e2, area). A face is a connected set of dense points with one
    normal (within 3 deg) on one plane; kept when both extents reach 3 sampling steps, its
    area is at least 10% of the model's surface (a face that dominates a view; the audit nut's
    sides, 5-8%, gave imprecise poses that won over the vote's) and it is elongated (in-plane
    variances at least 1.25 to 1: a hexagon, a disc or a square has no principal direction to
    lay on the patch's, and the turn in the plane would be a guess); the ``max_faces`` largest."""
    key = "planar_faces"
    if key in model._cache:
        return model._cache[key]
    faces = []
    if model.oriented:
        P, N, s = model.dense, model.dense_normals, model.step
        lab = _components(P, N, 0.8 * s, np.cos(np.radians(3.0)), 0.1 * s)
        total = len(P)
        for k in np.unique(lab):
            idx = np.flatnonzero(lab == k)
            if len(idx) < 0.02 * total or len(idx) < 20:
                continue
            c, e1, e2, n, uv, rms, elong = _frame(P[idx], N[idx].mean(0))
            ext = _extent(uv)
            if rms > 0.05 * s or ext.min() < 3 * s or elong < _ELONG:
                continue
            area = _area(uv, s)
            faces.append((c, e1, e2, n, ext, area, len(idx) / total))
        faces = [f for f in faces if f[6] >= 0.10]
        faces.sort(key=lambda f: -f[5])
        faces = faces[:max_faces]
    model._cache[key] = faces
    return faces


def _rot(a1, a2, a3):
    return np.stack([a1, a2, a3], 1)


def _support(model, scene, T: np.ndarray, eye: np.ndarray) -> int:
    """Model points facing ``eye`` at pose ``T`` with a search point within one sampling step."""
    R, t = T[:3, :3], T[:3, 3]
    Q = model.points @ R.T + t
    f = ((eye - Q) * (model.normals @ R.T)).sum(1) > 0
    d, _ = scene.tree.query(Q[f], k=1, distance_upper_bound=model.step)
    return int(np.count_nonzero(d < np.inf))


def _near(model, T: np.ndarray, others: list, dist: float, cos_min: float) -> bool:
    c = T[:3, :3] @ model.centre + T[:3, 3]
    for R, t, *_ in others:
        if np.linalg.norm(R @ model.centre + t - c) < dist and (np.trace(R.T @ T[:3, :3]) - 1) / 2 > cos_min:
            return True
    return False


def plane_hypotheses(model, scene, max_hyps: int = 12, per_patch: int = 2, min_cover: float = 0.75,
                     others: list = ()) -> list:
    """Poses (R, t, support, "plane") laying a planar model face on a scene patch of its size
    (module docstring). Per patch, the ``per_patch`` poses (over the matching faces and their
    turns) that put the most camera-facing model points on the search set; at most ``max_hyps``
    in all, most supported first. ``min_cover``: the least share of the face's area and of each
    extent the patch must show. A pose within 10% of the diameter and 10 deg of one of
    ``others`` (R, t, ...; the PPF hypotheses of the round) is left out: the vote has it already.
    Needs a camera centre (the patch normals point to it) and a mesh model."""
    faces = model_faces(model)
    if not faces or scene.viewpoint is None or len(scene.points) < 20:
        return []
    s, eye = model.step, scene.viewpoint
    P, N = scene.points, scene.normals
    lab = _components(P, N, 1.6 * s, np.cos(np.radians(12.0)), 0.35 * s)
    counts = np.bincount(lab)
    min_area = min(f[5] for f in faces) * min_cover
    max_ext = max(f[4][0] for f in faces) * 1.25 + 2 * s
    out = []
    for k in np.flatnonzero(counts >= max(8, 0.5 * min_area / (s * s))):
        idx = np.flatnonzero(lab == k)
        c, e1, e2, n, uv, rms, elong = _frame(P[idx], N[idx].mean(0))
        if rms > 0.4 * s or elong < _ELONG:
            continue
        ext = _extent(uv)
        if ext[0] > max_ext:
            continue
        area = _area(uv, s)
        mine = []
        for fc, f1, f2, fn, fext, farea, _ in faces:
            if not (min_cover * farea <= area <= 1.2 * farea + 4 * s * s):
                continue
            if np.any(ext < min_cover * fext - s) or np.any(ext > 1.15 * fext + 1.5 * s):
                continue
            turns = [(e1, e2), (-e1, -e2)]
            Mf = _rot(f1, f2, fn)
            for a1, a2 in turns:
                T = np.eye(4)
                T[:3, :3] = _rot(a1, a2, n) @ Mf.T
                T[:3, 3] = c - T[:3, :3] @ fc
                mine.append((_support(model, scene, T, eye), T))
        mine.sort(key=lambda x: -x[0])
        out.extend(mine[:per_patch])
    out.sort(key=lambda x: -x[0])
    cos10 = np.cos(np.radians(10.0))
    out = [(v, T) for v, T in out if not _near(model, T, others, 0.1 * model.diameter, cos10)]
    return [(T[:3, :3], T[:3, 3], float(v), "plane") for v, T in out[:max_hyps]]
