"""Roll search for parts with a near-continuous symmetry (a solid of revolution plus a small
feature: a shaft with a key, a pin with a flat, a bushing with a notch).

For such a part every roll about its axis explains the scene almost equally well; only the
feature decides, and it is often no larger than the sampling step, so neither the verification
score nor the fine ICP from the nearest of a few rolls finds it. The roll is searched instead: the
scene points around an instance that lie in the band the feature sweeps when the part rolls
(in the model's cylindrical coordinates) are scored for every roll on a fine grid by their
capped point-to-plane distance to the placed model; the points on the round bulk cost every roll
the same, the feature's points decide.

Everything here is detected from the model: the axis (an edge of the minimal box about which
every turn of a coarse grid maps the surface onto itself) and the feature (the surface points
that some turn about that axis moves off the surface).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

_FIT = 0.85          # share of the surface a turn must map onto the surface (as recognize's _SELF_FIT)
_GRID_PASS = 0.9     # share of the coarse turns that must pass for a continuous symmetry
_MARGIN = 2.0        # cost (points at the cap) the best roll must save over the current one


def _turn(a: np.ndarray, th: float) -> np.ndarray:
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * K @ K


def _pp_cost(tree: cKDTree, pts: np.ndarray, nrm: np.ndarray, q: np.ndarray, cap: float, spacing: float):
    """Capped point-to-plane distance of each point ``q`` to the surface sampled by ``pts`` /
    ``nrm`` (nearest sample; the full distance when the nearest sample is farther than
    ``spacing`` along the surface)."""
    d, j = tree.query(q, k=1, distance_upper_bound=cap + spacing)
    ok = j < len(pts)
    e = np.full(len(q), cap)
    if ok.any():
        v = q[ok] - pts[j[ok]]
        en = np.abs(np.einsum("ij,ij->i", v, nrm[j[ok]]))
        tang = np.sqrt(np.maximum(d[ok] ** 2 - en ** 2, 0.0))
        e[ok] = np.minimum(np.where(tang <= spacing, en, d[ok]), cap)
    return e


def _surf_dist(tree: cKDTree, pts: np.ndarray, nrm: np.ndarray, q: np.ndarray, cap: float, spacing: float,
               k: int = 4):
    """Distance of each point ``q`` to the nearest of the tangent planes of its ``k`` nearest
    surface samples that lie within ``spacing`` of it along the surface, capped at ``cap`` (at an
    edge one of them is on the point's own face)."""
    d, j = tree.query(q, k=k, distance_upper_bound=cap + spacing)
    e = np.full(len(q), cap)
    for c in range(k):
        ok = j[:, c] < len(pts)
        if not ok.any():
            continue
        jj = j[ok, c]
        v = q[ok] - pts[jj]
        dn = np.einsum("ij,ij->i", v, nrm[jj])
        tang = np.linalg.norm(v - dn[:, None] * nrm[jj], axis=1)
        e[ok] = np.where(tang <= spacing, np.minimum(e[ok], np.abs(dn)), e[ok])
    return np.minimum(e, cap)


def _ray_cost(tree: cKDTree, pts: np.ndarray, nrm: np.ndarray, q: np.ndarray, eye: np.ndarray, cap: float,
              spacing: float, k: int = 4):
    """Distance of each point ``q`` along its camera ray (from ``eye``, one per point) to the
    nearest of its ``k`` nearest surface samples' tangent planes that face the camera and lie
    within ``spacing`` of the point along the surface, capped at ``cap`` (the sensor's noise is
    along the ray)."""
    _, j = tree.query(q, k=k, distance_upper_bound=cap + spacing)
    j = j.reshape(len(q), k)
    ok = j < len(pts)
    jj = np.where(ok, j, 0)
    u = q - eye
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = q[:, None, :] - pts[jj]
    n = nrm[jj]
    un = np.einsum("ij,ikj->ik", u, n)
    dn = np.einsum("ikj,ikj->ik", v, n)
    tang2 = np.einsum("ikj,ikj->ik", v, v) - dn * dn
    along = np.abs(dn) / np.maximum(-un, 0.25)
    good = ok & (un < 0) & (tang2 <= spacing * spacing)
    return np.minimum(np.where(good, along, cap).min(1), cap)


def surface_sample(points: np.ndarray, normals: np.ndarray, step: float):
    """The model surface at a sixth of the sampling step (points, unit normals; from the dense
    sample the model was prepared from), kept for the roll search: a key or a flat is often no
    wider than the sampling step."""
    from cellctl.vision.preprocess import voxel_down
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    pcd = voxel_down(pcd, step / 6.0)
    n = np.asarray(pcd.normals)
    return np.asarray(pcd.points).copy(), n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _fine_surface(model):
    """The surface the roll and turn searches score against: ``model._cache["surface"]``
    (``surface_sample``) or the dense model, with its along-surface tolerance."""
    if "surface" in model._cache:
        sp, sn = model._cache["surface"]
        return sp, sn, 0.25 * model.step
    return model.dense, model.dense_normals, 0.5 * model.step


def _patch_mask(X: np.ndarray, spacing: float) -> np.ndarray:
    """Which points of ``X`` lie in a patch (5 or more of them within 3 x ``spacing``): a feature
    is a patch, a few stray samples moved off (a sparse spot of the sample) are not."""
    cnt = cKDTree(X).query_ball_point(X, r=3.0 * spacing, return_length=True)
    return cnt >= 5


def _soft_cost(tree, sp, sn, Q, E, cap, spacing, s, k=4):
    """Per point of ``Q``: a Gaussian kernel (width ``s``) of its distance to the surface ``sp`` /
    ``sn``, along its camera ray from ``E`` (one eye per point) or, with ``E`` None, to the
    surface: 1 for a point the surface does not explain, 0 for one on it (soft count)."""
    e = _pp_cost(tree, sp, sn, Q, cap, spacing) if E is None else _ray_cost(tree, sp, sn, Q, E, cap, spacing, k)
    return 1.0 - np.exp(-0.5 * (e / s) ** 2)


def roll_axis(model, axes: np.ndarray, mid: np.ndarray):
    """The model's near-continuous symmetry: (unit axis, point on it, band cells, cell size,
    surface points, surface normals) or None. ``axes`` (rows) and ``mid``: the edge directions
    and centre of the model's minimal box; the surface: ``model._cache["surface"]``
    (``surface_sample``) or the dense model. The band: the (radius, height) cells about the axis
    of the surface points that some turn moves off the surface, grown by the cost cap (the only
    places where the scene can tell the rolls apart); the surface kept is the part of it in the
    band. Cached on the model (and stored by ``save_model``)."""
    hit = model._cache.get("roll_axis")
    if hit is not None:
        return hit or None
    step = model.step
    tree = cKDTree(model.dense)
    rng = np.random.default_rng(0)
    Q = model.dense[rng.choice(len(model.dense), min(400, len(model.dense)), replace=False)] - mid
    found = None
    for a in axes:
        a = a / np.linalg.norm(a)
        ths = np.radians(np.arange(6.0, 360.0, 12.0))
        ok = 0
        for th in ths:
            d, _ = tree.query(Q @ _turn(a, th).T + mid, k=1, distance_upper_bound=0.5 * step)
            ok += float(np.mean(d < 0.5 * step)) >= _FIT
        if ok >= _GRID_PASS * len(ths):
            found = a
            break
    if found is None:
        model._cache["roll_axis"] = False
        return None
    a = found
    sp, sn, spacing = _fine_surface(model)
    stree = cKDTree(sp)
    cap = 0.5 * step
    # (most turns: a sampling gap or a stray sample moves off for one turn or two)
    n_off = np.zeros(len(sp), dtype=np.int64)
    turns = np.radians(np.arange(30.0, 360.0, 30.0))
    for th in turns:
        e = _surf_dist(stree, sp, sn, (sp - mid) @ _turn(a, th).T + mid, cap, spacing)
        n_off += e > 0.25 * step
    off = n_off > len(turns) // 2
    if off.sum() > 4:
        off[np.flatnonzero(off)[~_patch_mask(sp[off], spacing)]] = False
    if not off.any() or off.mean() > 0.3:
        # no feature (a plain solid of revolution: every roll is the same pose) or no small one
        model._cache["roll_axis"] = False
        return None
    cell = 0.25 * step
    base = np.floor(_rz(sp[off] - mid, a) / cell).astype(np.int64)
    grow = int(np.ceil(cap / cell)) + 1
    g = np.arange(-grow, grow + 1)
    du, dv = np.meshgrid(g, g, indexing="ij")
    cells = np.unique((base[:, None, :] + np.stack([du.ravel(), dv.ravel()], 1)[None]).reshape(-1, 2), axis=0)
    keep = _in_band(sp - mid, a, cells, cell)
    out = (a, mid.copy(), cells, cell, sp[keep].copy(), sn[keep].copy(), spacing)
    model._cache["roll_axis"] = out
    return out


def axis_arrays(axis) -> dict:
    """``roll_axis``'s result (or False: none) as arrays for ``save_model``."""
    if not axis:
        return {"roll_axis": np.zeros(0)}
    a, mid, cells, cell, sp, sn, spacing = axis
    return {"roll_axis": np.concatenate([a, mid, [cell, spacing]]), "roll_cells": cells,
            "roll_surface": np.concatenate([sp, sn], 1)}


def axis_from_arrays(z):
    """The inverse of ``axis_arrays`` (``z``: the loaded file)."""
    v = np.array(z["roll_axis"], dtype=np.float64)
    if len(v) == 0:
        return False
    S = np.array(z["roll_surface"], dtype=np.float64).reshape(-1, 6)
    return (v[:3], v[3:6], np.array(z["roll_cells"], dtype=np.int64).reshape(-1, 2), float(v[6]),
            S[:, :3].copy(), S[:, 3:].copy(), float(v[7]))


def _rz(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(radius, height) of points ``q`` (relative to a point on the axis) about unit axis ``a``."""
    z = q @ a
    r = np.linalg.norm(q - np.outer(z, a), axis=1)
    return np.stack([r, z], 1)


def _in_band(q: np.ndarray, a: np.ndarray, cells: np.ndarray, cell: float) -> np.ndarray:
    """Which points ``q`` (relative to the axis point) fall in the band's (radius, height) cells."""
    k = np.floor(_rz(q, a) / cell).astype(np.int64)
    lo = cells.min(0)
    span = cells.max(0) - lo + 1
    code = lambda c: (c[:, 0] - lo[0]) * span[1] + (c[:, 1] - lo[1])
    inside = ((k >= lo) & (k < lo + span)).all(1)
    out = np.zeros(len(q), dtype=bool)
    out[inside] = np.isin(code(k[inside]), code(cells))
    return out


def roll_tree(model, axis) -> cKDTree:
    """KD-tree of the band surface of ``axis`` (built once per model)."""
    tree = model._cache.get("roll_tree")
    if tree is None:
        tree = model._cache["roll_tree"] = cKDTree(axis[4])
    return tree


def band_ball(axis):
    """Centre (model frame) and radius of a ball holding the band of ``axis``."""
    a, mid, cells, cell = axis[:4]
    r = (cells[:, 0].max() + 1) * cell
    z0, z1 = cells[:, 1].min() * cell, (cells[:, 1].max() + 1) * cell
    return mid + a * (0.5 * (z0 + z1)), float(np.hypot(r, 0.5 * (z1 - z0)))


def roll_pose(model, T: np.ndarray, scene_pts: np.ndarray, axis, eye=None, max_points: int = 400):
    """The roll of pose ``T`` about the model's continuous symmetry ``axis`` (``roll_axis``) that
    the scene points ``scene_pts`` (scene frame, near the instance) support best, with the camera
    centre ``eye`` (scene frame; None: distances to the surface, not along the rays): (pose, cost
    saved over ``T``) or None when no roll is better by more than ``_MARGIN``.

    The cost of a roll: over the scene points in the feature's band, a Gaussian kernel (width a
    sixth of the sampling step) of their distance along the camera ray to the rolled model's
    surface facing the camera (capped at half a step): the number of points the roll does not
    explain, soft. Rolls on a 6 degree grid with at most ``max_points // 4`` points (the two
    nearest surface samples each), then 0.5 degrees over +-6 degrees about the best with at most
    ``max_points`` (the four nearest), the minimum placed by a parabola through the costs within
    2 degrees of the least."""
    a, mid, cells, cell, sp, sn, spacing = axis
    step = model.step
    cap, s = 0.5 * step, step / 6.0
    q = (np.asarray(scene_pts, dtype=np.float64) - T[:3, 3]) @ T[:3, :3] - mid
    q = q[_in_band(q, a, cells, cell)]
    if len(q) < 5:
        return None
    if len(q) > max_points:
        q = q[np.linspace(0, len(q) - 1, max_points).astype(int)]
    nc = max_points // 4
    qc = q[np.linspace(0, len(q) - 1, nc).astype(int)] if len(q) > nc else q
    tree = roll_tree(model, axis)
    eye_m = None if eye is None else T[:3, :3].T @ (np.asarray(eye, dtype=np.float64) - T[:3, 3]) - mid

    def costs(ths, pts, kk=4):
        # the model rolled by ``th`` sees the scene points (and the camera) rolled by ``-th``;
        # all rolls in one query
        Rs = np.stack([_turn(a, -th) for th in ths])
        Q = np.einsum("kij,nj->kni", Rs, pts).reshape(-1, 3) + mid
        E = None if eye_m is None else np.repeat(Rs @ eye_m, len(pts), axis=0) + mid
        return _soft_cost(tree, sp, sn, Q, E, cap, spacing, s, kk).reshape(len(ths), len(pts)).sum(1)

    ths = np.radians(np.arange(-180.0, 180.0, 6.0))
    th = float(ths[int(np.argmin(costs(ths, qc, 2)))])
    loc = th + np.radians(0.5) * np.arange(-12, 13)
    cl = costs(np.concatenate([[0.0], loc]), q)
    c0, cl = cl[0], cl[1:]
    k = int(np.argmin(cl))
    best = float(cl[k])
    th = float(loc[k])
    w = slice(max(0, k - 6), min(len(cl), k + 7))
    c2 = np.polyfit(loc[w] - loc[k], cl[w], 2)
    if c2[0] > 0:
        th = float(np.clip(loc[k] - c2[1] / (2 * c2[0]), loc[w][0], loc[w][-1]))
    gain = float(c0) - best
    if gain <= _MARGIN:
        return None
    F = np.eye(4)
    F[:3, :3] = _turn(a, th)
    F[:3, 3] = mid - F[:3, :3] @ mid
    return T @ F, gain


# Discrete near-symmetries (a gear's tooth turns and flips, a plate's quarter turns): the turn of
# an instance that the feature points support best, with the same cost as the roll.

def turn_features(model, turns: np.ndarray):
    """Where the model's near-symmetric ``turns`` (K x 4 x 4, model frame) and the model differ:
    (feature points: the turned surface's points off the surface and the surface's points the
    turned surface misses, over every turn; the fine surface near them and under every turn of
    them, its normals, the along-surface tolerance), or False when the turns leave no such point
    (exact symmetries). From ``model._cache["surface"]`` (``surface_sample``) or the dense model.
    Cached on the model (and stored by ``save_model``)."""
    hit = model._cache.get("turn_feat")
    if hit is not None:
        return hit
    step = model.step
    sp, sn, spacing = _fine_surface(model)
    cap = 0.5 * step
    tree = cKDTree(sp)
    D = []

    def patches(X):
        return X[:0] if len(X) < 5 else X[_patch_mask(X, spacing)]

    for F in turns:
        Q = sp @ F[:3, :3].T + F[:3, 3]
        D.append(patches(Q[_surf_dist(tree, sp, sn, Q, cap, spacing) > 0.25 * step]))
        Fi = np.linalg.inv(F)
        D.append(patches(sp[_surf_dist(tree, sp, sn, sp @ Fi[:3, :3].T + Fi[:3, 3], cap, spacing) > 0.25 * step]))
    D = np.concatenate(D) if D else np.zeros((0, 3))
    if len(D):
        # one point per cell of half the tolerance (the turns' features overlap)
        _, first = np.unique(np.floor(D / (0.5 * spacing)).astype(np.int64), axis=0, return_index=True)
        D = D[np.sort(first)]
    if len(D) < 5:
        model._cache["turn_feat"] = False
        return False
    # the surface a scene point near a feature can reach under any turn
    back = np.concatenate([D] + [D @ np.linalg.inv(F)[:3, :3].T + np.linalg.inv(F)[:3, 3] for F in turns])
    d, _ = cKDTree(back).query(sp, k=1, distance_upper_bound=2.0 * cap + spacing)
    keep = d < 2.0 * cap + spacing
    out = (D, sp[keep].copy(), sn[keep].copy(), spacing)
    model._cache["turn_feat"] = out
    return out


def feature_arrays(feat) -> dict:
    """``turn_features``' result (or False) as arrays for ``save_model``."""
    if feat is False:
        return {"turn_feat_meta": np.zeros(0)}
    D, sp, sn, spacing = feat
    return {"turn_feat_meta": np.array([spacing]), "turn_feat_points": D,
            "turn_feat_surface": np.concatenate([sp, sn], 1)}


def feature_from_arrays(z):
    """The inverse of ``feature_arrays`` (``z``: the loaded file)."""
    v = np.array(z["turn_feat_meta"], dtype=np.float64)
    if len(v) == 0:
        return False
    S = np.array(z["turn_feat_surface"], dtype=np.float64).reshape(-1, 6)
    return (np.array(z["turn_feat_points"], dtype=np.float64).reshape(-1, 3), S[:, :3].copy(), S[:, 3:].copy(),
            float(v[0]))


def feature_trees(model, feat):
    """KD-trees of the feature points and of their surface (built once per model)."""
    t = model._cache.get("turn_feat_trees")
    if t is None:
        t = model._cache["turn_feat_trees"] = (cKDTree(feat[0]), cKDTree(feat[1]))
    return t


def best_turn(model, T: np.ndarray, scene_pts: np.ndarray, turns: np.ndarray, feat, eye=None,
              max_points: int = 800):
    """Of pose ``T`` and its near-symmetric turns ``T @ turns[k]``, the one the scene points
    ``scene_pts`` (scene frame, near the instance) within half a step of a feature point
    (``turn_features``) support best, by the roll's cost (soft count of points not explained
    along their camera ray from ``eye``, or by distance without it, by the fine surface): (k,
    cost saved over ``T``) or None when no turn is better by more than ``_MARGIN``."""
    D, sp, sn, spacing = feat
    step = model.step
    cap, s = 0.5 * step, step / 6.0
    dtree, stree = feature_trees(model, feat)
    q = (np.asarray(scene_pts, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]
    d, _ = dtree.query(q, k=1, distance_upper_bound=cap)
    q = q[d < cap]
    if len(q) < 5:
        return None
    if len(q) > max_points:
        q = q[np.linspace(0, len(q) - 1, max_points).astype(int)]
    eye_m = None if eye is None else T[:3, :3].T @ (np.asarray(eye, dtype=np.float64) - T[:3, 3])
    Fs = np.concatenate([np.eye(4)[None], turns])
    Fi = np.linalg.inv(Fs)
    # the model turned by F sees the scene points (and the camera) turned by F^-1; all in one query
    Q = (np.einsum("kij,nj->kni", Fi[:, :3, :3], q) + Fi[:, None, :3, 3]).reshape(-1, 3)
    E = None if eye_m is None else np.repeat(Fi[:, :3, :3] @ eye_m + Fi[:, :3, 3], len(q), axis=0)
    c = _soft_cost(stree, sp, sn, Q, E, cap, spacing, s).reshape(len(Fs), len(q)).sum(1)
    k = int(np.argmin(c))
    if k == 0 or c[0] - c[k] <= _MARGIN:
        return None
    return k - 1, float(c[0] - c[k])
