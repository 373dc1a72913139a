"""Pose quality of a model-to-scene registration: fitness, inlier RMSE, overlap, confidence, ambiguity.

Public API (stable):

- ``fitness_rmse(model, scene, T_scene_model, distance) -> (fitness, rmse)``
- ``overlap(model, scene, T_scene_model, distance) -> float``
- ``confidence(fitness, overlap, *, model_is_complete, rmse=0, distance=0, full=None) -> float`` in [0, 1]
- ``max_view_fraction(points, *, views=26) -> float``
- ``ambiguous(best, alternatives, *, ratio=0.97, min_angle_deg=5, min_distance=...) -> (bool, n)``
- ``slide_ratio(model, scene, T_scene_model, distance, shift) -> float``
- ``free_space_violation(model_points, model_normals, scene, T_scene_model, margin, *, pixel, viewpoint) -> float``
- ``face_boundary(points, normals, step, offset) -> (points, normals, directions)``
- ``boundary_continuation(boundary, scene, T_scene_model, distance, offset, *, viewpoint, prior) -> float``
- ``assess(model, scene, T_scene_model, distance, *, candidates=(), model_is_complete=True) -> dict``

Distances in metres.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from cellctl.vision.preprocess import points_of


def fitness_rmse(model, scene, T_scene_model, distance: float) -> tuple[float, float]:
    """Fraction of model points (mapped by T) with a scene point within ``distance``, and the RMSE
    (metres) of those inlier distances (inf when there is none)."""
    from scipy.spatial import cKDTree

    m = points_of(model)
    s = points_of(scene)
    if len(m) == 0 or len(s) == 0:
        return 0.0, math.inf
    T = np.asarray(T_scene_model, dtype=float)
    d, _ = cKDTree(s).query(m @ T[:3, :3].T + T[:3, 3], distance_upper_bound=distance)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, math.inf
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2)))


def overlap(model, scene, T_scene_model, distance: float, *, model_tree=None) -> float:
    """Of the scene points inside the model's bounding box (in the model frame, grown by
    ``distance``), the fraction lying within ``distance`` of a model point. Near 1 when what the
    scene shows where the model sits is the model; low for a pose in clutter. 0 when the box is
    empty. ``model_tree``: a cKDTree of the model points when the caller has one."""
    from scipy.spatial import cKDTree

    m = points_of(model)
    s = points_of(scene)
    if len(m) == 0 or len(s) == 0:
        return 0.0
    T = np.asarray(T_scene_model, dtype=float)
    s_m = (s - T[:3, 3]) @ T[:3, :3]                 # scene points in the model frame
    lo, hi = m.min(0) - distance, m.max(0) + distance
    inside = np.all((s_m >= lo) & (s_m <= hi), axis=1)
    if not inside.any():
        return 0.0
    d, _ = (model_tree if model_tree is not None else cKDTree(m)).query(s_m[inside], distance_upper_bound=distance)
    return float(np.isfinite(d).mean())


_VIEW_FRACTION_CACHE: dict = {}


def max_view_fraction(points, *, views: int = 26) -> float:
    """The largest fraction of a model's points one camera sees, over ``views`` directions around
    it (Open3D hidden-point removal from 3 diameters away): about 1 for a single-view scan, about
    0.5 for a model sampled all around. Kept in memory per point set (a daemon locating the same
    model again does not repeat the 26 hidden-point removals)."""
    import hashlib

    import open3d as o3d

    P = points_of(points)
    if len(P) < 20:
        return 1.0
    key = (hashlib.sha1(np.ascontiguousarray(P, dtype=np.float64).tobytes()).hexdigest(), int(views))
    if key in _VIEW_FRACTION_CACHE:
        return _VIEW_FRACTION_CACHE[key]
    if len(P) > 2000:  # the fraction hardly changes on an evenly thinned copy
        P = P[:: int(np.ceil(len(P) / 2000))]
    c = P.mean(0)
    D = float(np.linalg.norm(P.max(0) - P.min(0))) or 1.0
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    # directions spread evenly on the sphere (Fibonacci lattice), deterministic
    k = np.arange(views) + 0.5
    phi = np.arccos(1 - 2 * k / views)
    th = np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    best = 0.0
    for d in dirs:
        try:
            _, idx = pcd.hidden_point_removal(c + 3.0 * D * d, 100.0 * D)
        except RuntimeError:
            continue
        best = max(best, len(idx) / len(P))
    if len(_VIEW_FRACTION_CACHE) >= 32:
        _VIEW_FRACTION_CACHE.pop(next(iter(_VIEW_FRACTION_CACHE)))
    _VIEW_FRACTION_CACHE[key] = best or 1.0
    return best or 1.0


def confidence(fitness: float, overlap_: float, *, model_is_complete: bool, rmse: float = 0.0,
               distance: float = 0.0, full: float | None = None) -> float:
    """Score in [0, 1]: the geometric mean of the fitness normalised by what one view can show
    (a complete model shows at most about half its surface to one camera, so 0.45 counts as full;
    a scan used as model 0.8) and the overlap, times 1 - (rmse / distance)^2 when ``distance`` > 0
    (inliers spread evenly up to the threshold — a chance alignment — score low). ``full``
    overrides that normalisation (e.g. from ``max_view_fraction`` for a cloud model)."""
    if full is None:
        full = 0.45 if model_is_complete else 0.8
    f = max(0.0, min(1.0, fitness / full))
    o = max(0.0, min(1.0, overlap_))
    tight = 1.0
    if distance > 0 and np.isfinite(rmse):
        tight = max(0.0, 1.0 - (rmse / distance) ** 2)
    elif distance > 0:
        tight = 0.0
    return float(np.sqrt(f * o) * tight)


def ambiguous(best, alternatives, *, ratio: float = 0.97, min_angle_deg: float = 5.0,
              min_distance: float = 0.0) -> tuple[bool, int]:
    """Whether other poses fit about as well as the best (symmetric parts).

    ``best`` = (T, fitness); ``alternatives`` = [(T, fitness), ...]. Counts alternatives that differ
    from the best by more than ``min_angle_deg`` or ``min_distance`` (metres) and whose fitness is at
    least ``ratio`` x the best. Returns (ambiguous, number of such poses)."""
    from cellctl.geometry import rotation_angle

    Tb, fb = best
    n = 0
    for T, f in alternatives:
        if f < ratio * fb:
            continue
        ang = math.degrees(rotation_angle(np.asarray(Tb)[:3, :3], np.asarray(T)[:3, :3]))
        dist = float(np.linalg.norm(np.asarray(Tb)[:3, 3] - np.asarray(T)[:3, 3]))
        if ang > min_angle_deg or dist > max(min_distance, 1e-9):
            n += 1
    return n > 0, n


def slide_ratio(model, scene, T_scene_model, distance: float, shift: float) -> float:
    """How well the pose stays supported when slid: the largest fitness ratio f(T shifted) / f(T)
    over shifts of ``shift`` metres, both ways, along the three principal axes of the model points
    that found a scene point. Near 1 when the evidence does not pin the position down (only a
    plane of the model matched a larger plane of the scene); well below 1 for a located part,
    whose surfaces end where the scene's do. Rotations are not tried: a symmetric part may turn
    freely and still be located. 1.0 when nothing matched."""
    from scipy.spatial import cKDTree

    m = points_of(model)
    s = points_of(scene)
    if len(m) == 0 or len(s) < 3:
        return 1.0
    T = np.asarray(T_scene_model, dtype=float)
    q = m @ T[:3, :3].T + T[:3, 3]
    # only scene points inside the model's box grown by shift + distance can be within reach
    lo, hi = q.min(0) - (shift + distance), q.max(0) + (shift + distance)
    s = s[np.all((s >= lo) & (s <= hi), axis=1)]
    if len(s) < 3:
        return 1.0
    tree = cKDTree(s)
    d, _ = tree.query(q, distance_upper_bound=distance, workers=2)
    ok = np.isfinite(d)
    if ok.sum() < 3:
        return 1.0
    inl = q[ok]
    _, _, axes = np.linalg.svd(inl - inl.mean(0), full_matrices=False)
    # the six shifted copies in one query (two worker threads; the counts do not depend on them)
    shifts = np.concatenate([sign * shift * axes for sign in (1.0, -1.0)])
    ds, _ = tree.query((q[None] + shifts[:, None]).reshape(-1, 3), distance_upper_bound=distance, workers=2)
    counts = np.isfinite(ds).reshape(len(shifts), len(q)).sum(1)
    return float(counts.max()) / float(ok.sum())


class DirectionDepth(NamedTuple):
    """The nearest depth the camera saw per viewing direction: directions binned into square cells
    of ``pix`` (tangent units, i.e. metres per metre of depth), ``keys`` the sorted cell keys,
    ``zmin`` the nearest depth (metres) in each. Points are relative to the camera, z forward.
    ``grid``: the same as a dense array over the cells' bounding rectangle (``origin`` its first
    cell; nearest depth, inf where nothing was seen) when that rectangle is small enough, so a
    lookup is one array index instead of a binary search."""
    pix: float
    keys: np.ndarray
    zmin: np.ndarray
    grid: np.ndarray | None = None
    origin: tuple = (0, 0)

    @classmethod
    def build(cls, a, pix: float) -> "DirectionDepth":
        """From points ``a`` (N x 3, camera-relative, z > 0) at cell size ``pix``."""
        cells = cls.cells_of(a, pix)
        lin = _cell_key(cells)
        order = np.lexsort((a[:, 2], lin))
        u, first = np.unique(lin[order], return_index=True)
        zmin = a[order][first, 2]
        grid, origin = None, (0, 0)
        if len(cells):
            lo, hi = cells.min(0), cells.max(0)
            shape = hi - lo + 1
            if int(shape[0]) * int(shape[1]) <= max(4 * len(u), 1 << 16):
                grid = np.full((int(shape[0]), int(shape[1])), np.inf)
                c = cells[order][first]
                grid[c[:, 0] - lo[0], c[:, 1] - lo[1]] = zmin
                origin = (int(lo[0]), int(lo[1]))
        return cls(float(pix), u, zmin, grid, origin)

    @staticmethod
    def cells_of(q, pix: float):
        """Integer cell indices (N x 2) of camera-relative points ``q`` (z > 0)."""
        return np.floor(q[:, :2] / q[:, 2:3] / pix).astype(np.int64)

    def lookup(self, cells, dx: int = 0, dy: int = 0):
        """(seen, zmin) for ``cells`` shifted by (dx, dy): whether the camera saw anything in that
        direction, and the nearest depth there (meaningful where seen)."""
        if self.grid is not None:
            gx = cells[:, 0] + (dx - self.origin[0])
            gy = cells[:, 1] + (dy - self.origin[1])
            nx, ny = self.grid.shape
            inside = (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)
            z = self.grid[np.where(inside, gx, 0), np.where(inside, gy, 0)]
            seen = inside & np.isfinite(z)
            return seen, z
        lin = _cell_key(cells, dx, dy)
        j = np.clip(np.searchsorted(self.keys, lin), 0, len(self.keys) - 1)
        return self.keys[j] == lin, self.zmin[j]


def _cell_key(cells, dx: int = 0, dy: int = 0):
    return (cells[:, 0] + dx) * 1_000_003 + (cells[:, 1] + dy)


def free_space_violation(model_points, model_normals, scene, T_scene_model, margin: float, *,
                         pixel: float, viewpoint=(0.0, 0.0, 0.0)) -> float:
    """For a scene seen by one camera at ``viewpoint`` (metres, scene frame): of the model points
    facing the camera at the pose, the fraction lying more than ``margin`` metres in front of the
    nearest surface the camera saw in their direction (depth map of the scene, ``pixel`` metres
    per pixel at the scene's median depth, nearest depth over the 3 x 3 pixels around). A located part has almost none; a pose on clutter
    that lets the model stick out over the table or background has many (the camera saw through
    it). Directions without scene points do not count. 0 when no model point faces the camera."""
    P = points_of(model_points)
    N = np.asarray(model_normals, dtype=float)
    S = points_of(scene)
    vp = np.asarray(viewpoint, dtype=float)
    T = np.asarray(T_scene_model, dtype=float)
    q = P @ T[:3, :3].T + T[:3, 3]
    facing = np.sum((N @ T[:3, :3].T) * (vp - q), axis=1) > 0.0
    q = q[facing] - vp
    q = q[q[:, 2] > 1e-6]
    a = S - vp
    a = a[a[:, 2] > 1e-6]
    if len(q) == 0 or len(a) < 10:
        return 0.0
    pix = float(pixel) / float(np.median(a[:, 2]))
    # only the scene directions the model covers matter (all depths: occluders included)
    uq = q[:, :2] / q[:, 2:3]
    ua = a[:, :2] / a[:, 2:3]
    lo, hi = uq.min(0) - 2 * pix, uq.max(0) + 2 * pix
    a = a[np.all((ua >= lo) & (ua <= hi), axis=1)]
    if len(a) == 0:
        return 0.0
    depth = DirectionDepth.build(a, pix)
    # the nearest depth over the 3 x 3 pixels around each model point, so a point on the part's
    # silhouette is compared with the part's own depth seen next to it, not the table behind
    k = DirectionDepth.cells_of(q, pix)
    near = np.full(len(q), np.inf)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            hit, z = depth.lookup(k, dx, dy)
            near = np.where(hit, np.minimum(near, z), near)
    seen = np.isfinite(near)
    if not seen.any():
        return 0.0
    return float(np.sum(seen & (q[:, 2] < near - margin))) / float(seen.sum())


def face_boundary(points, normals, step: float, offset: float):
    """Points on the outline of a model's faces, for ``boundary_continuation``: (points, normals,
    outward in-plane directions), each N x 3. A point is on a face's outline when the model points
    within 3 ``step`` (metres) that share its face (normal within 25 deg, within half a step of its
    tangent plane) lie on one side of it (their centroid more than 0.9 step off); the direction
    points away from them. Kept only where the face's continuation ``offset`` metres beyond the
    outline lies outside the solid and off its surface (outward normals assumed): a face ending
    at a concave edge continues into the part itself, which says nothing about the scene."""
    from scipy.spatial import cKDTree

    P = np.asarray(points_of(points), dtype=float)
    N = np.asarray(normals, dtype=float)
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    if len(P) < 10 or len(N) != len(P):
        return empty
    tree = cKDTree(P)
    r = 3.0 * step
    _, j = tree.query(P, k=min(64, len(P)), distance_upper_bound=r)
    ok = j < len(P)
    jj = np.where(ok, j, 0)
    d = P[jj] - P[:, None, :]
    along = np.einsum("nkd,nd->nk", d, N)
    ok &= (np.einsum("nkd,nd->nk", N[jj], N) > math.cos(math.radians(25.0))) & (np.abs(along) < 0.5 * step)
    cnt = ok.sum(1)
    d = d - along[..., None] * N[:, None, :]
    off = np.einsum("nk,nkd->nd", ok.astype(float), d) / np.maximum(cnt, 1)[:, None]
    norm = np.linalg.norm(off, axis=1)
    edge = (cnt >= 5) & (norm > 0.3 * r)
    if not edge.any():
        return empty
    E = -off[edge] / norm[edge, None]
    B, BN = P[edge], N[edge]
    ext = B + offset * E
    dd, k = tree.query(ext)
    keep = (np.sum((ext - P[k]) * N[k], axis=1) > 0.0) & (dd > 0.5 * offset)
    return B[keep], BN[keep], E[keep]


def boundary_continuation(boundary, scene, T_scene_model, distance: float, offset: float, *,
                          viewpoint=(0.0, 0.0, 0.0), prior: int = 20, planes=()) -> float:
    """For a scene seen by one camera at ``viewpoint``: of the model's face-outline points
    (``face_boundary``) facing the camera at the pose and seen (3 or more scene points within
    ``distance`` metres), the share where the scene surface carries on past the outline in the
    face's own plane: ``offset`` metres beyond it (outwards, in the face plane) the scene is as
    dense as at the outline point (30 % of its count within ``distance``) and its local plane
    (the scene points within ``offset``) has the face's normal (within 30 deg). A part seen on its
    own ends where its faces end (the camera sees past its outline, or a surface at another
    angle); a pose that lays the model flush into a larger surface, e.g. an L-bracket into the
    corner of a box, leaves the box's faces running on past the bracket's outline. ``prior``: that
    many outline points added to the count as not continued, so a few outline points (a smooth
    part has few face edges) give a small share. ``planes``: [(unit normal, d), ...] of the
    scene's support planes (tables, walls): a continuation lying within 2 ``distance`` of one is
    not counted (a cylinder lying on a table meets it tangentially along its contact line). 0
    when no outline point is seen."""
    from scipy.spatial import cKDTree

    B, BN, E = boundary
    if len(B) == 0:
        return 0.0
    T = np.asarray(T_scene_model, dtype=float)
    vp = np.asarray(viewpoint, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    q = B @ R.T + t
    n = BN @ R.T
    facing = np.sum(n * (vp - q), axis=1) > 0.0
    q, n = q[facing], n[facing]
    if len(q) == 0:
        return 0.0
    qp = q + offset * (E[facing] @ R.T)
    S = points_of(scene)
    lo, hi = q.min(0) - 2.0 * offset, q.max(0) + 2.0 * offset
    S = S[np.all((S >= lo) & (S <= hi), axis=1)]
    if len(S) < 10:
        return 0.0
    tree = cKDTree(S)
    cq = tree.query_ball_point(q, distance, return_length=True)
    cp = tree.query_ball_point(qp, distance, return_length=True)
    seen = cq >= 3
    on = np.zeros(len(qp), dtype=bool)
    for pn, pd in planes:
        on |= np.abs(qp @ np.asarray(pn, dtype=float) + float(pd)) <= 2.0 * distance
    cand = np.flatnonzero(seen & (cp >= 0.3 * cq) & ~on)
    cont = 0
    if len(cand):
        # the scene's local plane beyond the outline (PCA of its nearest points within offset)
        _, j = tree.query(qp[cand], k=min(16, len(S)), distance_upper_bound=offset)
        ok = j < len(S)
        X = S[np.where(ok, j, 0)]
        w = ok.astype(float)
        m = np.einsum("nk,nkd->nd", w, X) / np.maximum(w.sum(1), 1.0)[:, None]
        Y = (X - m[:, None, :]) * w[..., None]
        C = np.einsum("nki,nkj->nij", Y, Y)
        _, V = np.linalg.eigh(C)
        agree = np.abs(np.sum(V[:, :, 0] * n[cand], axis=1)) >= math.cos(math.radians(30.0))
        cont = int(np.sum(agree & (ok.sum(1) >= 6)))
    return float(cont) / float(int(seen.sum()) + prior)


# a pose whose fitness survives a slide of 10 % of the model diameter this well is not located
SLIDE_SHIFT_REL = 0.1
SLIDE_MAX_RATIO = 0.9


def assess(model, scene, T_scene_model, distance: float, *, candidates=(),
           model_is_complete: bool = True, min_distance: float | None = None,
           slide_scene=None, diameter: float | None = None, full: float | None = None,
           slide: float | None = None, model_tree=None) -> dict:
    """All quality figures of a pose as a plain dict: fitness, rmse (metres), overlap, confidence,
    ambiguous (bool), equivalent_poses (count of other poses fitting as well).

    ``candidates`` = [(T, score), ...] — the poses tried (the chosen one among them), all scored
    the same way; the ambiguity test runs on them (see ``ambiguous``). With ``diameter`` (metres)
    the slide test runs on ``slide_scene`` (default ``scene``): a pose whose support survives a
    slide of ``SLIDE_SHIFT_REL`` x diameter (``slide`` >= ``SLIDE_MAX_RATIO``) gets confidence 0
    and ``unconstrained`` True. ``slide``: that ratio when already computed (``slide_ratio`` of the
    same model, scene, pose, distance and shift), so the caller can run it beside the rest;
    ``model_tree``: a cKDTree of the model points (for the overlap)."""
    fit, rmse = fitness_rmse(model, scene, T_scene_model, distance)
    ov = overlap(model, scene, T_scene_model, distance, model_tree=model_tree)
    conf = confidence(fit, ov, model_is_complete=model_is_complete, rmse=rmse, distance=distance, full=full)
    if diameter:
        if slide is None:
            slide = slide_ratio(model, scene if slide_scene is None else slide_scene, T_scene_model, distance,
                                SLIDE_SHIFT_REL * diameter)
        if slide >= SLIDE_MAX_RATIO:
            conf = 0.0
    md = min_distance if min_distance is not None else 10 * distance
    amb, n = False, 0
    cands = [(np.asarray(T), float(f)) for T, f in candidates]
    if cands:
        j = int(np.argmax([f for _, f in cands]))
        amb, n = ambiguous(cands[j], cands[:j] + cands[j + 1:], min_distance=md)
    return {"fitness": fit, "rmse": rmse, "overlap": ov, "confidence": conf, "ambiguous": amb,
            "equivalent_poses": n, "slide": slide, "unconstrained": bool(slide is not None and slide >= SLIDE_MAX_RATIO)}
