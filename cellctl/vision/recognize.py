"""Multi-instance recognition of a known model in a cluttered scene (bin picking, tabletop clutter).

Pipeline: sample the model and the scene at a step tied to the model diameter; remove large
support planes from the search set; generate pose hypotheses with point-pair-feature voting
(Drost et al. 2010), FPFH matching with geometric-consistency grouping and/or SHOT-like
descriptors with Hough voting in local reference frames; refine each with ICP; verify each
against the whole scene (explained model surface, free-space violations along the camera rays,
occlusion is not penalised, scene surface continuing the model smoothly is clutter); choose the
instances jointly and conflict-aware: the surface of accepted and of other plausible instances is
not clutter, and non-conflicting choices only (symmetric equivalents explain the same scene
points, so they count once).

Conventions: metres inside; a pose ``T_scene_model`` maps model coordinates to the scene
(p_scene = T @ p_model). The scene is a single view whose camera centre is ``viewpoint``
(the origin for a cloud in the camera frame; estimated from the pixel grid of an organized cloud).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from cellctl.vision import recognize_excuse as excuse
from cellctl.vision import recognize_facing as facing
from cellctl.vision import recognize_planar as planar
from cellctl.vision import recognize_ppf as ppf
from cellctl.vision import recognize_ring as ring
from cellctl.vision import recognize_roll as roll
from cellctl.vision import recognize_shot as shot
from cellctl.vision.preprocess import estimate_normals, open3d_threads, voxel_down

log = logging.getLogger(__name__)

METHODS = ("ppf", "fpfh", "shot")


@dataclass
class RecognitionParams:
    """Tuning of ``recognize``; lengths relative to the model diameter unless stated."""

    methods: tuple[str, ...] = ("ppf",)
    sample_rel: float = 0.05          # sampling step / model diameter
    sample_step: float | None = None  # absolute sampling step (metres), overrides sample_rel
    max_refs: int = 700               # PPF scene reference points (at most)
    max_hypotheses: int = 20          # hypotheses refined and verified per round
    max_instances: int = 10
    rounds: int = 3                   # search again where the instances found leave the scene unexplained
    min_score: float = 0.4            # confidence needed to report an instance
    remove_planes: int = 6            # support planes removed from the search set (not from verification)
    icp: bool = True
    viewpoint: tuple[float, float, float] | None = None
    seed: int = 0
    workers: int = 2                  # threads for PPF voting and hypothesis refinement (same results for any)


@dataclass
class Instance:
    """One recognised instance. ``score``: confidence in [0, 1] (explained visible surface minus
    free-space violations); ``fitness``: fraction of the expected-visible model surface with a
    scene point within the inlier distance; ``rmse`` metres over those inliers."""

    T_scene_model: np.ndarray
    score: float
    fitness: float
    rmse: float
    method: str
    support: int
    violations: float = 0.0

    def to_json(self) -> dict:
        return {"T_scene_model": np.asarray(self.T_scene_model, dtype=float).round(9).tolist(),
                "score": round(float(self.score), 6), "fitness": round(float(self.fitness), 6),
                "rmse": round(float(self.rmse), 9), "method": self.method, "support": int(self.support)}


@dataclass
class PreparedModel:
    """A model sampled for recognition (build once, reuse for every scene)."""

    points: np.ndarray            # sampled points (metres)
    normals: np.ndarray           # outward (mesh) or outward-oriented estimated normals
    dense: np.ndarray             # denser sample used for verification
    dense_normals: np.ndarray
    diameter: float
    step: float
    centre: np.ndarray
    oriented: bool = False        # normals known to point outwards (mesh models)
    view_fraction: float = 0.5    # fraction of the model surface a good view shows (80th percentile)
    _cache: dict = field(default_factory=dict)

    def ppf_table(self, signed: bool = False) -> ppf.PPFModel:
        key = ("ppf", bool(signed))
        if key not in self._cache:
            self._cache[key] = ppf.build_model(self.points, self.normals, dist_step=self.step, signed=signed)
        return self._cache[key]

    def warm(self, signed: bool | None = None) -> PreparedModel:
        """Build every per-model structure ``recognize`` uses (the PPF table with its bucket
        index, the ICP and verification clouds and trees, the model axes, minimal box and solid) now,
        so that each ``recognize`` call does scene work only. ``signed``: the table variant
        (None: signed for a mesh model, i.e. a scene with a known camera centre)."""
        signed = self.oriented if signed is None else bool(signed)
        ppf.prepare_votes(self.ppf_table(signed=signed))
        _icp_source(self)
        _dense_target(self)
        _dense_tree(self)
        _model_axes(self)
        _model_box(self)
        _near_symmetries(self)
        if self.oriented:
            _interior(self)
        return self


MODEL_CACHE_VERSION = 4   # 2: the near-symmetries (_near_symmetries) are stored; 3: the solid (_interior);
#                           4: the roll axis and its band surface (recognize_roll.roll_axis)


def save_model(model: PreparedModel, path) -> None:
    """Write ``model`` and the PPF tables built for it so far to ``path`` (.npz, written to a
    temporary file and renamed, so a reader never sees half a file)."""
    import os
    from pathlib import Path

    path = Path(path)
    arrays = {"points": model.points, "normals": model.normals, "dense": model.dense,
              "dense_normals": model.dense_normals, "centre": model.centre,
              "meta": np.array([model.diameter, model.step, model.view_fraction, float(model.oriented)])}
    if "near_sym" in model._cache:
        arrays["near_sym"] = model._cache["near_sym"]
    if "roll_axis" in model._cache:
        arrays.update(roll.axis_arrays(model._cache["roll_axis"]))
    if "turn_feat" in model._cache:
        arrays.update(roll.feature_arrays(model._cache["turn_feat"]))
    if "interior" in model._cache:
        occ, lo, cell, cells = model._cache["interior"]
        arrays.update({"interior_occ": occ, "interior_lo": lo, "interior_cell": np.array([cell]),
                       "interior_cells": cells})
    for signed in (False, True):
        t = model._cache.get(("ppf", signed))
        if t is not None:
            p = f"ppf{int(signed)}_"
            arrays.update({p + "points": t.points, p + "normals": t.normals, p + "keys": t.keys, p + "ref": t.ref,
                           p + "alpha": t.alpha, p + "R_ref": t.R_ref,
                           p + "meta": np.array([t.dist_step, t.angle_bins, t.alpha_bins, t.diameter])})
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load_model(path) -> PreparedModel:
    """A model written by ``save_model`` (with its PPF tables). Raises OSError / ValueError /
    KeyError for a missing or damaged file."""
    with np.load(path) as z:
        diameter, step, view_fraction, oriented = (float(v) for v in z["meta"])
        model = PreparedModel(points=z["points"], normals=z["normals"], dense=z["dense"],
                              dense_normals=z["dense_normals"], diameter=diameter, step=step, centre=z["centre"],
                              oriented=bool(oriented), view_fraction=view_fraction)
        if "near_sym" in z:
            model._cache["near_sym"] = np.array(z["near_sym"], dtype=np.float64).reshape(-1, 4, 4)
        if "roll_axis" in z:
            model._cache["roll_axis"] = roll.axis_from_arrays(z)
        if "turn_feat_meta" in z:
            model._cache["turn_feat"] = roll.feature_from_arrays(z)
        if "interior_occ" in z:
            model._cache["interior"] = (np.array(z["interior_occ"], dtype=bool), np.array(z["interior_lo"]),
                                        float(z["interior_cell"][0]), np.array(z["interior_cells"]))
        for signed in (False, True):
            p = f"ppf{int(signed)}_"
            if p + "keys" in z:
                dist_step, angle_bins, alpha_bins, t_diam = (float(v) for v in z[p + "meta"])
                model._cache[("ppf", signed)] = ppf.PPFModel(
                    z[p + "points"], z[p + "normals"], dist_step, int(angle_bins), int(alpha_bins), t_diam,
                    z[p + "keys"], z[p + "ref"], z[p + "alpha"], z[p + "R_ref"], signed)
    return model


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def hull_diameter(points: np.ndarray) -> float:
    """Largest distance between two points (metres), over the convex hull vertices."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 2:
        return 0.0
    try:
        V = P[ConvexHull(P).vertices]
    except (QhullError, ValueError):   # flat or degenerate point set
        V = P[np.random.default_rng(0).choice(len(P), min(len(P), 2000), replace=False)]
    if len(V) > 3000:
        V = V[np.random.default_rng(0).choice(len(V), 3000, replace=False)]
    d2 = ((V[:, None, :] - V[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


def prepare_model(points: np.ndarray | None = None, normals: np.ndarray | None = None, *, mesh=None,
                  params: RecognitionParams | None = None) -> PreparedModel:
    """Sample a model given as a cloud (N x 3 metres, optional normals) or an Open3D triangle mesh.

    Mesh normals are used as they are; cloud normals are estimated and oriented outwards from the
    centroid when absent. Raises ValueError for a model with fewer than 10 points."""
    o3d = _o3d()
    params = params or RecognitionParams()
    if mesh is not None:
        mesh = o3d.geometry.TriangleMesh(mesh)
        mesh.compute_triangle_normals()
        area = mesh.get_surface_area()
        diam = hull_diameter(np.asarray(mesh.vertices))
        step = params.sample_step or params.sample_rel * diam
        n = int(np.clip(8 * area / (step / 2) ** 2, 2000, 200000))
        o3d.utility.random.seed(params.seed)   # the same sample (and results) in every run
        pcd = mesh.sample_points_uniformly(number_of_points=n, use_triangle_normal=True)
    else:
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        P = P[np.isfinite(P).all(1)]
        if len(P) < 10:
            raise ValueError(f"model has {len(P)} finite points; need at least 10")
        diam = hull_diameter(P)
        step = params.sample_step or params.sample_rel * diam
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        if normals is not None and len(normals) == len(P):
            pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
        else:
            pcd = estimate_normals(voxel_down(pcd, step / 3) if len(P) > 20000 else pcd,
                                   radius=1.5 * step, max_nn=40, orient="outward")
    if diam <= 0:
        raise ValueError("model has zero extent")
    coarse = voxel_down(pcd, step)
    fine = voxel_down(pcd, step / 2)
    if not coarse.has_normals():
        coarse = estimate_normals(coarse, radius=2 * step, orient="outward")
        fine = estimate_normals(fine, radius=step, orient="outward")
    pts = np.asarray(coarse.points)
    nrm = _unit(np.asarray(coarse.normals))
    # how much of the model one view shows: ~1 for a scanned patch, ~0.3-0.5 for a whole part
    k = np.arange(64) + 0.5
    phi, th = np.arccos(1 - 2 * k / 64), np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    view_fraction = float(np.percentile(((_unit(np.asarray(fine.normals)) @ dirs.T) > 0.05).mean(0), 80))
    model = PreparedModel(view_fraction=max(view_fraction, 0.05), points=pts, normals=nrm, dense=np.asarray(fine.points),
                          dense_normals=_unit(np.asarray(fine.normals)), diameter=diam, step=step,
                          centre=pts.mean(0), oriented=mesh is not None)
    if pcd.has_normals():   # the surface finer than the step, for the roll search (recognize_roll)
        model._cache["surface"] = roll.surface_sample(np.asarray(pcd.points), np.asarray(pcd.normals), step)
    return model


def _unit(n: np.ndarray) -> np.ndarray:
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def estimate_viewpoint(points: np.ndarray, grid_index: np.ndarray, shape: tuple[int, int]) -> np.ndarray | None:
    """Camera centre of an organized cloud (pixel grid known) by a DLT fit of the projection.

    ``points`` N x 3 (metres) with their row-major ``grid_index`` in an H x W grid. Returns the
    centre (3,) or None when the fit is poor (a cloud that is not a pinhole image)."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 50 or grid_index is None:
        return None
    H, W = shape
    v, u = np.divmod(np.asarray(grid_index), W)
    sel = np.random.default_rng(0).choice(len(P), min(len(P), 5000), replace=False)
    X, uu, vv = P[sel], u[sel].astype(float) + 0.5, v[sel].astype(float) + 0.5
    mu, sd = X.mean(0), X.std() or 1.0
    Xn = (X - mu) / sd
    Xh = np.c_[Xn, np.ones(len(Xn))]
    un, vn = (uu - W / 2) / W, (vv - H / 2) / W
    A = np.zeros((2 * len(Xn), 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -un[:, None] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -vn[:, None] * Xh
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    Pm = Vt[-1].reshape(3, 4)
    proj = Xh @ Pm.T
    err = np.hypot(proj[:, 0] / proj[:, 2] - un, proj[:, 1] / proj[:, 2] - vn) * W
    if not np.isfinite(err).all() or np.median(err) > 2.0:
        return None
    _, _, Vc = np.linalg.svd(Pm)
    c = Vc[-1]
    if abs(c[3]) < 1e-12:
        return None
    return c[:3] / c[3] * sd + mu


def _min3(img: np.ndarray) -> np.ndarray:
    """3 x 3 minimum filter with +inf outside the image (``minimum_filter(img, size=3,
    mode="constant", cval=np.inf)``, the same values: a minimum is exact), as two passes of
    shifted ``np.minimum``: cheaper than scipy's filter on the small images of single poses."""
    p = np.full((img.shape[0] + 2, img.shape[1] + 2), np.inf)
    p[1:-1, 1:-1] = img
    m = np.minimum(np.minimum(p[:-2], p[1:-1]), p[2:])
    return np.minimum(np.minimum(m[:, :-2], m[:, 1:-1]), m[:, 2:])


class _ZBuffer:
    """Angular range image of a point set seen from ``viewpoint`` (for visibility tests)."""

    def __init__(self, viewpoint: np.ndarray, axis: np.ndarray, bin_rad: float):
        self.c = np.asarray(viewpoint, dtype=np.float64)
        z = _unit(np.asarray(axis, dtype=np.float64)[None])[0]
        x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        self.B = np.stack([x, np.cross(z, x), z])   # rows: camera-like axes
        self.bin = bin_rad

    def coords(self, pts: np.ndarray):
        d = (pts - self.c) @ self.B.T
        r = np.linalg.norm(d, axis=1)
        a = np.arctan2(d[:, 0], d[:, 2])
        b = np.arctan2(d[:, 1], np.hypot(d[:, 0], d[:, 2]))
        return np.floor(a / self.bin).astype(np.int64), np.floor(b / self.bin).astype(np.int64), r

    def build(self, pts: np.ndarray, pad: int = 2, coords=None):
        iu, iv, r = self.coords(pts) if coords is None else coords
        self.u0, self.v0 = iu.min() - pad, iv.min() - pad
        self.shape = (int(iu.max() - self.u0 + pad + 1), int(iv.max() - self.v0 + pad + 1))
        if self.shape[0] * self.shape[1] > 9_000_000:
            raise ValueError("scene too wide for the visibility buffer")
        img = np.full(self.shape, np.inf)
        np.minimum.at(img, (iu - self.u0, iv - self.v0), r)
        self.raw = img
        self.img = _min3(img)
        return self

    def lookup(self, pts: np.ndarray):
        iu, iv, r = self.coords(pts)
        iu, iv = iu - self.u0, iv - self.v0
        inside = (iu >= 0) & (iv >= 0) & (iu < self.shape[0]) & (iv < self.shape[1])
        zs = np.full(len(pts), np.inf)
        zs[inside] = self.img[iu[inside], iv[inside]]
        return zs, r


@dataclass
class PreparedScene:
    """A scene sampled for one model: search set (planes removed) and verification set."""

    points: np.ndarray            # search set at the model step, normals towards the viewpoint
    normals: np.ndarray
    tree: cKDTree
    fine: np.ndarray              # whole scene at half the step (verification)
    fine_tree: cKDTree
    viewpoint: np.ndarray | None
    zbuf: _ZBuffer | None
    all_points: np.ndarray = None     # whole scene at the model step (planes kept), for the clutter test
    all_normals: np.ndarray = None
    all_tree: cKDTree = None
    backs: list = field(default_factory=list)   # back planes (unit normal towards the camera, offset): see _back_planes
    occupied: tuple | None = None   # cells near the fine scene (_near_cells), for the verification's queries


def _support_planes(A: np.ndarray, model: PreparedModel, params: RecognitionParams):
    """Support planes of the scene sample ``A`` (N x 3, metres): RANSAC planes (fitted on a
    subsample, inliers over all points) whose connected patches are wider than 1.5 model
    diameters. Returns (keep mask, [(unit normal, indices of the removed patch points)])."""
    from cellctl.vision.segment import euclidean_clusters

    o3d = _o3d()
    step = model.step
    keep = np.ones(len(A), dtype=bool)
    removed_planes = []
    o3d.utility.random.seed(params.seed)
    for _ in range(max(0, params.remove_planes)):
        idx = np.flatnonzero(keep)
        if len(idx) < 100:
            break
        sub = idx[:: max(1, len(idx) // 4000)]
        plane, _ = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A[sub])).segment_plane(
            distance_threshold=0.6 * step, ransac_n=3, num_iterations=300)
        n, d = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            break
        inl = idx[np.abs(A[idx] @ (n / nn) + d / nn) <= 0.6 * step]
        if len(inl) < max(0.03 * len(A), 0.5 * len(model.points)):
            break
        removed = 0
        for comp in euclidean_clusters(A[inl], 2.0 * step, min_points=10):
            q = A[inl[comp]]
            if np.linalg.norm(q.max(0) - q.min(0)) > 1.5 * model.diameter:
                keep[inl[comp]] = False
                removed_planes.append((n / nn, inl[comp]))
                removed += len(comp)
        if removed == 0:
            break
    return keep, removed_planes


def prepare_scene(points: np.ndarray, model: PreparedModel, *, params: RecognitionParams | None = None,
                  viewpoint=None) -> PreparedScene:
    """Sample a scene (N x 3 metres) for ``model``; ``viewpoint`` the camera centre (None: origin,
    checked for single-view consistency; the free-space test is dropped when it fails)."""
    params = params or RecognitionParams()
    with open3d_threads(1), _WorkerPool(params.workers):   # Open3D's threaded plane fit / ICP differ run to run
        return _prepare_scene(points, model, params=params, viewpoint=viewpoint)


def _prepare_scene(points: np.ndarray, model: PreparedModel, *, params: RecognitionParams | None = None,
                   viewpoint=None) -> PreparedScene:
    o3d = _o3d()
    params = params or RecognitionParams()
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(P.sum(1)).all():    # one pass when every point is finite (the usual case)
        P = P[np.isfinite(P).all(1)]
    if len(P) < 10:
        raise ValueError(f"scene has {len(P)} finite points; need at least 10")
    step = model.step
    vp_given = viewpoint is not None
    vp = np.asarray(viewpoint if vp_given else (0.0, 0.0, 0.0), dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    fine = voxel_down(pcd, step / 2)
    fine_pts = np.asarray(fine.points)
    if len(fine_pts) < 10:
        raise ValueError(f"scene covers {len(fine_pts)} cells of {step / 2 * 1e3:.3g} mm (half the model's "
                         f"sampling step); need at least 10")
    # the verification structures (visibility buffer, tree of the fine scene) on a second thread
    # while Open3D samples, estimates normals and fits planes (numpy and scipy release the GIL)
    ex = getattr(_POOL, "ex", None)
    if params.workers > 1 and ex is not None:
        job = ex.submit(_verification_set, fine_pts, vp, step)
        A, AN, keep, planes = _search_set(fine, model, params, vp)
        zbuf, fine_tree, occupied = job.result()
    else:
        A, AN, keep, planes = _search_set(fine, model, params, vp)
        zbuf, fine_tree, occupied = _verification_set(fine_pts, vp, step)
    S, N = A[keep], AN[keep]
    if len(S) < 10:
        S, N = A, AN
    return PreparedScene(points=S, normals=N, tree=cKDTree(S), fine=fine_pts, fine_tree=fine_tree, occupied=occupied,
                         viewpoint=vp if zbuf is not None else None, zbuf=zbuf,
                         all_points=A, all_normals=AN, all_tree=cKDTree(A),
                         backs=_back_planes(planes, A, fine_pts, vp, step) if zbuf is not None else [])


def _search_set(fine, model: PreparedModel, params: RecognitionParams, vp: np.ndarray):
    """The scene sampled at the model step (A, N x 3 metres), its normals towards ``vp`` and the
    mask of the points off the support planes."""
    o3d = _o3d()
    step = model.step
    A = np.asarray(voxel_down(fine, step).points)
    # Open3D's normals do not depend on its thread count (checked): they may use the workers
    o3d.utility.set_max_threads(max(1, params.workers))
    try:
        order = _spatial_order(A, 8.0 * step)
        AN = np.empty_like(A)
        AN[order] = _unit(np.asarray(estimate_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A[order])),
                                                      radius=2 * step, max_nn=40, orient="viewpoint",
                                                      viewpoint=vp).normals))
    finally:
        o3d.utility.set_max_threads(1)
    # remove support planes (floor, table, bin walls) from the search set: connected planar
    # patches wider than the model cannot be one of its faces
    keep, planes = _support_planes(A, model, params)
    return A, AN, keep, planes


def _spatial_order(P: np.ndarray, cell: float) -> np.ndarray:
    """A permutation of the points ``P`` that lists them cell by cell (cubes of edge ``cell``).
    A voxel grid hands its points out in hash order, so the neighbours of consecutive points lie
    all over memory; Open3D's normal of a point depends only on its neighbours (found by
    distance, whatever the order of the cloud), so the normals estimated on the points in this
    order and put back are the same bit for bit, in about a quarter of the time on a full frame
    (192 k points of the audit's nut_101: 2.6 -> 0.6 s CPU)."""
    ijk = np.floor((P - P.min(0)) / cell).astype(np.int64)
    return np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))


def _back_planes(planes: list, A: np.ndarray, fine_pts: np.ndarray, vp: np.ndarray, step: float) -> list:
    """The support planes (``_support_planes``' (normal, patch indices into ``A``)) that bound
    the scene at the back: seen from the camera at ``vp``, fewer than 0.2% of the fine scene's
    points lie more than two sampling steps beyond the plane (a floor or table everything else
    stands on; not the top of a bin wall, behind whose plane the bin floor and the parts lie).
    Returns (unit normal towards the camera, offset d) with n . p + d = 0 on the plane."""
    out = []
    for n, idx in planes:
        q = A[idx]
        d = -float(np.median(q @ n))
        if n @ vp + d < 0:            # orient the normal towards the camera
            n, d = -n, -d
        beyond = fine_pts @ n + d < -2.0 * step
        if beyond.mean() < 0.002:
            out.append((n, d))
    return out


def _through_back(model: PreparedModel, scene: PreparedScene, T: np.ndarray) -> bool:
    """Whether the model placed at ``T`` reaches more than one sampling step beyond a back plane of
    the scene (``_back_planes``): into the floor or table the scene shows everything standing
    on, which no solid part can occupy."""
    if not scene.backs:
        return False
    P = model.dense @ T[:3, :3].T + T[:3, 3]
    return any(float((P @ n + d).min()) < -model.step for n, d in scene.backs)


def _near_cells(fine_pts: np.ndarray, dist: float, max_cells: int = 16_000_000):
    """(grid, origin, cell) of the cells of edge ``1.01 * dist`` that hold a fine-scene point or
    touch one that does (26-neighbourhood): a point within ``dist`` of a scene point lies in such
    a cell (its coordinates differ by less than one cell from the scene point's, so its cell index
    by at most one), so a point in no such cell has no scene point within ``dist``. None for a
    scene wider than ``max_cells`` cells."""
    if len(fine_pts) == 0:
        return None
    cell = 1.01 * dist
    lo = fine_pts.min(0) - 2.0 * cell
    ijk = np.floor((fine_pts - lo) / cell).astype(np.int64)
    shape = ijk.max(0) + 3
    if float(np.prod(shape.astype(float))) > max_cells:
        return None
    g = np.zeros(tuple(shape), dtype=bool)
    g[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    for ax in range(3):                   # grow by one cell along each axis (26 neighbours)
        a = g.copy()
        lo_sl = [slice(None)] * 3
        hi_sl = [slice(None)] * 3
        lo_sl[ax], hi_sl[ax] = slice(0, -1), slice(1, None)
        a[tuple(lo_sl)] |= g[tuple(hi_sl)]
        a[tuple(hi_sl)] |= g[tuple(lo_sl)]
        g = a
    return g, lo, cell


def _may_be_near(occupied, Q: np.ndarray) -> np.ndarray:
    """Which points ``Q`` may have a fine-scene point within the distance ``occupied`` was built
    for (``_near_cells``): False only where there is certainly none."""
    g, lo, cell = occupied
    ijk = np.floor((Q - lo) / cell).astype(np.int64)
    ok = ((ijk >= 0) & (ijk < np.asarray(g.shape))).all(1)
    out = np.zeros(len(Q), dtype=bool)
    i = ijk[ok]
    out[ok] = g[i[:, 0], i[:, 1], i[:, 2]]
    return out


def _verification_set(fine_pts: np.ndarray, vp: np.ndarray, step: float):
    """Visibility buffer of the fine scene seen from ``vp`` (None when the scene is not one view
    from it), the KD-tree of the fine scene and its cells near a point (``_near_cells``, at the
    verification's inlier distance)."""
    zbuf = None
    axis = fine_pts.mean(0) - vp
    if np.linalg.norm(axis) > 1e-6:
        rng_med = float(np.median(np.linalg.norm(fine_pts - vp, axis=1)))
        try:
            zb = _ZBuffer(vp, axis, 0.6 * step / max(rng_med, 1e-6))
            iu, iv, r = zb.coords(fine_pts)
            zb.build(fine_pts, coords=(iu, iv, r))
            # hidden: behind the nearest point of its own bin and of each of the 8 bins around it
            # (a bin straddling a depth edge, or a steep face within one bin, holds points far
            # behind its nearest in a true single view; the bins beside it show that far side)
            near = np.where(np.isfinite(zb.raw), zb.raw, -np.inf)
            far = -_min3(-near)   # 3 x 3 maximum, -inf outside (scipy.ndimage not imported: start-up)
            hidden = float(np.mean(r > far[iu - zb.u0, iv - zb.v0] + 3 * step))
            if hidden < 0.1:
                zbuf = zb
            else:
                log.warning("scene is not a single view from viewpoint %s (%.0f%% of points hidden); "
                            "free-space test disabled", vp.round(3).tolist(), 100 * hidden)
        except ValueError as e:
            log.warning("visibility buffer not built: %s", e)
    # an unbalanced (sliding-midpoint) tree builds in ~60% of the time; its answers are the same
    return zbuf, cKDTree(fine_pts, balanced_tree=False), _near_cells(fine_pts, 0.75 * step)


def _hypotheses_ppf(model: PreparedModel, scene: PreparedScene, params: RecognitionParams):
    # signed features when both sides orient their normals (mesh model, scene seen from a known camera)
    table = model.ppf_table(signed=model.oriented and scene.viewpoint is not None)
    n = len(scene.points)
    step = max(1, int(np.ceil(n / params.max_refs)))
    refs = np.arange(np.random.default_rng(params.seed).integers(step), n, step)
    parts = _map(lambda r: ppf.vote(table, scene.points, scene.normals, r, tree=scene.tree, peaks_per_ref=1),
                 [r for r in np.array_split(refs, max(1, params.workers)) if len(r)], params.workers)
    R, t, v = (np.concatenate([p[i] for p in parts]) for i in range(3))
    keep = np.argsort(-v)[: 4000]
    cl = ppf.cluster_poses(R[keep], t[keep], v[keep], model.centre, dist_thresh=0.1 * model.diameter,
                           angle_thresh=np.radians(25), max_clusters=4 * params.max_hypotheses)
    return [(Ri, ti, s, "ppf") for Ri, ti, s in _diverse(cl, model, params.max_hypotheses)]


_POOL = threading.local()   # the worker threads of the recognize call running on this thread


class _WorkerPool:
    """``workers`` threads kept for one ``recognize`` / ``prepare_scene`` call (every ``_map`` of
    the call uses them instead of starting threads of its own); an enclosing call's pool is
    reused. Jobs never wait for other jobs, so nesting cannot deadlock."""

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))

    def __enter__(self):
        self.own = None
        if self.workers > 1 and getattr(_POOL, "ex", None) is None:
            from concurrent.futures import ThreadPoolExecutor

            self.own = _POOL.ex = ThreadPoolExecutor(max_workers=self.workers)
        return self

    def __exit__(self, *exc):
        if self.own is not None:
            _POOL.ex = None
            self.own.shutdown(wait=True)
        return False


def _map(fn, items: list, workers: int) -> list:
    """``[fn(x) for x in items]``, on ``workers`` threads (numpy, scipy and Open3D release the GIL
    in their heavy loops); the order, and so the result, does not depend on ``workers``."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    ex = getattr(_POOL, "ex", None)
    if ex is not None:
        return list(ex.map(fn, items))
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(fn, items))


def _diverse(hyps, model: PreparedModel, limit: int, per_place: int = 3):
    """Strongest hypotheses first, at most ``per_place`` whose model centres lie close together,
    so that one well-seen instance does not crowd the others out."""
    out, centres = [], []
    for h in hyps:
        c = h[0] @ model.centre + h[1]
        if sum(np.linalg.norm(c - c2) < 0.25 * model.diameter for c2 in centres) >= per_place:
            continue
        out.append(h)
        centres.append(c)
        if len(out) >= limit:
            break
    return out


def _fpfh(pts, nrm, radius):
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    f = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100))
    return np.asarray(f.data).T.copy()


def _hypotheses_fpfh(model: PreparedModel, scene: PreparedScene, params: RecognitionParams):
    r = 5 * model.step
    if "fpfh" not in model._cache:
        model._cache["fpfh"] = _fpfh(model.points, model.normals, r)
    fm = model._cache["fpfh"]
    fs = _fpfh(scene.points, scene.normals, r)
    s_idx, m_idx, _ = shot.match_features(fs, fm, ratio=0.95, max_matches=1500)
    groups = shot.geometric_consistency_groups(scene.points, model.points, s_idx, m_idx,
                                               gc_size=1.0 * model.step, min_size=6,
                                               max_groups=params.max_hypotheses)
    return [(R, t, s, "fpfh") for R, t, s in groups]


def _hypotheses_shot(model: PreparedModel, scene: PreparedScene, params: RecognitionParams):
    rad = 6 * model.step
    if "shot" not in model._cache:
        mt = cKDTree(model.dense)
        lrf = shot.local_reference_frames(model.points, model.dense, rad, mt)
        desc = shot.shot_descriptors(model.points, lrf, model.dense, model.dense_normals, rad, mt)
        model._cache["shot"] = (lrf, desc)
    m_lrf, m_desc = model._cache["shot"]
    # scene support: the fine cloud near the search set, normals towards the viewpoint
    o3d = _o3d()
    vp = scene.viewpoint if scene.viewpoint is not None else np.zeros(3)
    near = scene.tree.query(scene.fine, k=1, distance_upper_bound=model.step)[0] < np.inf
    sup = estimate_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.fine[near])),
                           radius=2 * model.step, max_nn=40, orient="viewpoint", viewpoint=vp)
    sp, sn = np.asarray(sup.points), _unit(np.asarray(sup.normals))
    st = cKDTree(sp)
    s_lrf = shot.local_reference_frames(scene.points, sp, rad, st)
    s_desc = shot.shot_descriptors(scene.points, s_lrf, sp, sn, rad, st)
    s_idx, m_idx, _ = shot.match_features(s_desc, m_desc, ratio=0.95, max_matches=2000)
    groups = shot.hough_lrf_groups(scene.points, s_lrf, model.points, m_lrf, s_idx, m_idx, model.centre,
                                   bin_size=0.1 * model.diameter, min_votes=5,
                                   max_groups=params.max_hypotheses)
    return [(R, t, s, "shot") for R, t, s in groups]


def _icp_source(model: PreparedModel):
    """The model's sampled points as an Open3D cloud (built once, shared by the ICP threads)."""
    src = model._cache.get("icp_src")
    if src is None:
        o3d = _o3d()
        src = model._cache["icp_src"] = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    return src


_ICP_STAGES = ((2.0, 15), (0.8, 10))   # (max correspondence distance in sampling steps, iterations)


def _icp_target(model: PreparedModel, scene: PreparedScene, T: np.ndarray):
    """The search points around the placed model as an Open3D cloud with normals (None when
    fewer than 10)."""
    o3d = _o3d()
    c = T[:3, :3] @ model.centre + T[:3, 3]
    near = scene.tree.query_ball_point(c, r=0.75 * model.diameter + 2 * model.step)
    if len(near) < 10:
        return None
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.points[near]))
    tgt.normals = o3d.utility.Vector3dVector(scene.normals[near])
    return tgt


def _icp_stage(model: PreparedModel, tgt, T: np.ndarray, stage: int, eye: np.ndarray | None = None):
    """One stage of the hypothesis ICP (point-to-plane, Tukey kernel): (T, fitness), fitness the
    share of the model points with a target point within the stage's distance. With a camera
    centre ``eye`` and a mesh model, only the model points facing the camera (recognize_facing)."""
    reg = _o3d().pipelines.registration
    dist, it = _ICP_STAGES[stage]
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=model.step))
    src = facing.facing_source(model, T, eye) if eye is not None and model.oriented else None
    res = reg.registration_icp(src or _icp_source(model), tgt, dist * model.step, T, est,
                               reg.ICPConvergenceCriteria(max_iteration=it))
    share = 1.0 if src is None else len(src.points) / len(model.points)   # of all the model points
    return np.asarray(res.transformation), float(res.fitness) * share


def _icp(model: PreparedModel, scene: PreparedScene, T: np.ndarray) -> np.ndarray:
    """Hypothesis ICP of the model's sampled points onto the search points near ``T`` (all stages)."""
    tgt = _icp_target(model, scene, T)
    if tgt is None:
        return T
    for stage in range(len(_ICP_STAGES)):
        T, _ = _icp_stage(model, tgt, T, stage, scene.viewpoint)
    return T


@dataclass(eq=False)
class _Check:
    """The terms of one pose's verification, kept so that the clutter term can be re-evaluated
    when neighbouring instances are accepted (their surface then no longer counts as clutter)."""

    fitness: float
    vfrac: float                  # free-space violations per visible model point
    evidence: float               # scale-down of a pose that shows only a sliver of the model
    rmse: float
    support: np.ndarray           # fine-scene indices explained (conflicts between instances)
    explained: np.ndarray         # all_points indices explained (claimed once accepted)
    loose: np.ndarray             # all_points indices of the ring around the model, not explained
    smooth: np.ndarray            # per loose point: continues the explained surface smoothly
    hidden: float = 0.0           # share of the visible model points unsupported behind the observed surface
    seen_evidence: float = 0.0    # ``evidence`` of the visible model points less the hidden ones

    def clutter(self, claimed: np.ndarray | None = None) -> float:
        """Share of the ring that continues the explained surface smoothly, ignoring ``claimed``
        points (bool over all_points: explained by accepted instances)."""
        loose, smooth = self.loose, self.smooth
        if claimed is not None and len(loose):
            free = ~claimed[loose]
            loose, smooth = loose[free], smooth[free]
        if len(self.explained) < 5 or len(loose) == 0:
            return 0.0
        return float(smooth.sum()) / max(len(loose), 0.25 * len(self.explained))

    def base(self) -> float:
        """The score without the clutter term (an upper bound of ``score``)."""
        return max(0.0, self.fitness - 4.0 * self.vfrac) * self.evidence

    def score(self, claimed: np.ndarray | None = None) -> float:
        return max(0.0, self.fitness - 4.0 * self.vfrac - 1.5 * self.clutter(claimed)) * self.evidence

    def seen_gain(self) -> float:
        """What the score would gain with the model points hidden behind other scene surface
        left out (the camera could not see them; a part whose features face the camera behind a
        neighbour loses fitness there that its rival turned about the face normal, its features
        tucked behind itself, does not): fitness and violations over the other visible points,
        the sliver scale-down by their number."""
        if self.hidden >= 1.0:
            return -self.base()
        f = (self.fitness - 4.0 * self.vfrac) / (1.0 - self.hidden)
        return max(0.0, f) * self.seen_evidence - self.base()


_EMPTY = np.zeros(0, np.int64)


def _dense_tree(model: PreparedModel) -> cKDTree:
    """KD-tree of the dense model in the model frame (built once per model)."""
    t = model._cache.get("dense_tree")
    if t is None:
        t = model._cache["dense_tree"] = cKDTree(model.dense)
    return t


def _in_box(model: PreparedModel, q: np.ndarray, dist: float) -> np.ndarray:
    """Which points ``q`` (model frame) lie within the dense model's axis-aligned box grown by
    ``dist`` (and 1 um): the only points that can have a dense model point within ``dist``, so
    the nearest-neighbour queries of the others, which find nothing, are skipped."""
    box = model._cache.get("dense_box")
    if box is None:
        box = model._cache["dense_box"] = (model.dense.min(0), model.dense.max(0))
    pad = dist + 1e-6
    return ((q >= box[0] - pad) & (q <= box[1] + pad)).all(1)


def _bounded_nn(model: PreparedModel, q: np.ndarray, dist: float):
    """``_dense_tree(model).query(q, k=1, distance_upper_bound=dist)`` (the same arrays), the
    points outside the grown box (``_in_box``) not queried."""
    box = _in_box(model, q, dist)
    d = np.full(len(q), np.inf)
    j = np.full(len(q), len(model.dense), dtype=np.intp)
    if box.any():
        d[box], j[box] = _dense_tree(model).query(q[box], k=1, distance_upper_bound=dist)
    return d, j


def _facing(points: np.ndarray, normals: np.ndarray, T: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """Which model points (model frame, with their normals) face a camera at ``viewpoint`` (scene
    frame, metres) when the model is placed at pose ``T``."""
    eye = T[:3, :3].T @ (viewpoint - T[:3, 3])
    return np.einsum("ij,ij->i", normals, eye - points) > 0.0


def _ring(model: PreparedModel, scene: PreparedScene, P: np.ndarray, thr: float, T: np.ndarray):
    """Scene points (all_points indices) the placed model (``P`` = dense model at pose ``T``)
    explains, the unexplained ring around it, and which ring points continue the explained
    surface smoothly (a model slid along a wall or a table, or the surface of a neighbouring
    instance)."""
    c = P.mean(0)
    r = float(np.sqrt(((P - c) ** 2).sum(1).max())) + 2.0 * model.step
    cand = np.asarray(scene.all_tree.query_ball_point(c, r=r), dtype=np.int64)
    if len(cand) == 0:
        return _EMPTY, _EMPTY, np.zeros(0, bool)
    # distances to the placed model, computed in the model frame (one tree per model)
    q = (scene.all_points[cand] - T[:3, 3]) @ T[:3, :3]
    dm, jm = _bounded_nn(model, q, 2.0 * model.step)
    near = dm < np.inf
    cand, dm, jm = cand[near], dm[near], jm[near]
    close = dm < thr
    if scene.viewpoint is not None and close.any():
        # the camera sees only model faces turned towards it: a scene point within ``thr`` of
        # the model's back faces only (the floor beside or under the face a part rests on) is
        # not the model's surface, neither explained nor in the ring
        front = _facing(model.dense, model.dense_normals, T, scene.viewpoint)
        back = np.flatnonzero(close)[~front[jm[close]]]
        if len(back):
            _, jk = _dense_tree(model).query(q[near][back], k=8, distance_upper_bound=thr)
            ok = jk < len(model.dense)
            close[back] = (ok & front[np.where(ok, jk, 0)]).any(1)
        c_ = np.flatnonzero(close)   # nor a point whose normal no visible model face near it shares
        close[c_[ring.off_surface(model, _dense_tree(model), q[near][c_], model.dense_normals[jm[c_]],
                                  scene.all_normals[cand[c_]] @ T[:3, :3], front, thr)]] = False
    explained = cand[close]
    loose = cand[dm >= 1.5 * thr]
    if len(explained) < 5 or len(loose) == 0:
        return explained, loose, np.zeros(len(loose), bool)
    et = cKDTree(scene.all_points[explained])
    _, j = et.query(scene.all_points[loose], k=1)
    e = explained[j]
    n_e = scene.all_normals[e]
    parallel = np.abs(np.einsum("ij,ij->i", n_e, scene.all_normals[loose])) > 0.9
    in_plane = ring.in_plane(model, scene.all_points[loose] - scene.all_points[e],
                             model.dense_normals[jm[close][j]] @ T[:3, :3].T, n_e, thr, _fine_noise(scene))
    return explained, loose, parallel & in_plane


def _dense_target(model: PreparedModel):
    """The dense model subsampled to at most ~2000 points, with its normals (the target of the
    fine ICP; built once per model)."""
    tgt = model._cache.get("dense_tgt")
    if tgt is None:
        k = max(1, len(model.dense) // 2000)
        tgt = model._cache["dense_tgt"] = (model.dense[::k].copy(), model.dense_normals[::k].copy())
    return tgt


def _pose_memo(model: PreparedModel, scene: PreparedScene, name: str) -> dict | None:
    """The memo of the per-pose step ``name`` for ``model`` on ``scene`` during one ``recognize``
    call (None outside one, or for another model): the final ICP and the verification are pure
    functions of the model, the scene and the pose, and the same pose comes back (a candidate
    accepted again after a prune, the pool's original of an instance refined earlier, a rival
    seen from two instances), so each pose is refined and verified once per call."""
    m = scene.__dict__.get("_memo")
    if m is None or m[0] is not model:
        return None
    return m[1].setdefault(name, {})


def _refine_fine(model: PreparedModel, scene: PreparedScene, T: np.ndarray) -> np.ndarray:
    """Final point-to-plane ICP of the fine scene around the instance onto the dense model's
    surface facing the camera (the model's normals are known, so no scene normals are estimated);
    returns T_scene_model (a pose refined before in this ``recognize`` call: the same result)."""
    memo = _pose_memo(model, scene, "fine")
    if memo is None:
        return _refine_fine_pose(model, scene, T)
    key = T.tobytes()
    hit = memo.get(key)
    if hit is None:
        hit = memo[key] = _refine_fine_pose(model, scene, T)
    return hit.copy()


_FINE_ICP = (0.5, 0.3, 2.5, 1.5)   # final ICP: max correspondence distance and Tukey k, in sampling steps
                                  # and in multiples of the fine scene's noise (the larger of the two)


def _fine_noise(scene: PreparedScene) -> float:
    """The noise of the fine scene's points along their surface normal (metres): the median over
    500 fixed points of the smallest principal spread of their 24 nearest fine points (on a plane,
    its noise; once per scene). A narrow final ICP window under noise leaves the pose where the
    hypothesis left it: a window of 0.5 steps at a noise of 0.37 steps recovered a third of a
    0.6 mm offset towards the camera."""
    v = scene.__dict__.get("_fine_noise")
    if v is None:
        P = scene.fine
        k = min(24, len(P))
        idx = np.random.default_rng(0).choice(len(P), size=min(500, len(P)), replace=False)
        _, nb = scene.fine_tree.query(P[idx], k=k)
        Q = P[nb] - P[nb].mean(1, keepdims=True)
        ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", Q, Q) / k)[:, 0]
        v = scene.__dict__["_fine_noise"] = float(np.sqrt(max(np.median(ev), 0.0)))
    return v


def _refine_fine_pose(model: PreparedModel, scene: PreparedScene, T: np.ndarray) -> np.ndarray:
    o3d = _o3d()
    c = T[:3, :3] @ model.centre + T[:3, 3]
    near = scene.fine_tree.query_ball_point(c, r=0.6 * model.diameter + 2 * model.step)
    if len(near) < 20:
        return T
    noise = _fine_noise(scene)
    win = max(_FINE_ICP[0] * model.step, _FINE_ICP[2] * noise)
    kernel = max(_FINE_ICP[1] * model.step, _FINE_ICP[3] * noise)
    near = np.sort(np.asarray(near, dtype=np.int64))
    # only scene points that can become correspondences (within two ICP distances of the model)
    dm, _ = _bounded_nn(model, (scene.fine[near] - T[:3, 3]) @ T[:3, :3], 2 * win)
    near = near[dm < np.inf]
    if len(near) < 20:
        return T
    near = near[:: max(1, len(near) // 2000)]
    mp, mn = _dense_target(model)
    if scene.viewpoint is not None:
        # back faces cannot be seen: scene points must not be pulled onto them
        front = _facing(mp, mn, T, scene.viewpoint)
        if front.sum() >= 20:
            mp, mn = mp[front], mn[front]
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mp))
    tgt.normals = o3d.utility.Vector3dVector(mn)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.fine[near]))
    reg = o3d.pipelines.registration
    res = reg.registration_icp(src, tgt, win, np.linalg.inv(T),
                               reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel)),
                               reg.ICPConvergenceCriteria(max_iteration=20))
    Tn = np.linalg.inv(np.asarray(res.transformation))
    # keep the refinement only when it stays close (no jump to a neighbour)
    if np.linalg.norm(Tn[:3, :3] @ model.centre + Tn[:3, 3] - c) > 0.1 * model.diameter:
        return T
    return Tn


def _visible(model: PreparedModel, scene: PreparedScene, P: np.ndarray, T: np.ndarray):
    """Which points of the placed dense model ``P`` (at pose ``T``) the camera would see (facing
    it, not hidden by the model itself), the scene's unsplatted range in each point's bin and the
    point's range (metres; every point visible and ranges inf / 0 without a camera centre)."""
    thr = 0.75 * model.step
    if scene.zbuf is not None:
        # visible model points: nearest to the camera in their (splatted) bin, facing it
        zb = scene.zbuf
        iu, iv, r = zb.coords(P)
        iu0, iv0 = iu.min() - 1, iv.min() - 1
        iu, iv = iu - iu0, iv - iv0
        img = np.full((iu.max() + 2, iv.max() + 2), np.inf)
        np.minimum.at(img, (iu, iv), r)
        img = _min3(img)
        # tolerance covers the range change across the splat on faces tilted up to ~70 deg
        vis = r <= img[iu, iv] + thr + 3.0 * model.step
        Nw = model.dense_normals @ T[:3, :3].T
        facing = np.einsum("ij,ij->i", Nw, zb.c - P) / np.maximum(r, 1e-9)
        vis &= facing > 0.05
        # the scene's nearest range in the same bin, unsplatted (free-space test): the splat
        # would carry the near side of a depth edge over the bins next to it and hide a model
        # that overhangs the object it was fitted to; only unsupported model points are tested,
        # so a sampling gap on the true surface is not counted
        ju, jv = iu + (iu0 - zb.u0), iv + (iv0 - zb.v0)
        inside = (ju >= 0) & (jv >= 0) & (ju < zb.shape[0]) & (jv < zb.shape[1])
        zs = np.full(len(P), np.inf)
        zs[inside] = zb.raw[ju[inside], jv[inside]]
        rr = r
    else:
        vis = np.ones(len(P), dtype=bool)
        zs, rr = np.full(len(P), np.inf), np.zeros(len(P))
    return vis, zs, rr


def _verify(model: PreparedModel, scene: PreparedScene, T: np.ndarray, min_base: float = -np.inf) -> _Check:
    """Explained visible surface, free-space violations, clutter ring and supporting scene points
    of a pose. A pose whose score without the clutter term is below ``min_base`` (the caller
    drops it) gets no clutter ring (empty ``explained`` / ``loose``). A pose verified before in
    this ``recognize`` call is not verified again (``_pose_memo``; the same check)."""
    memo = _pose_memo(model, scene, "verify")
    if memo is None:
        return _verify_pose(model, scene, T, min_base)
    key = T.tobytes()
    hit = memo.get(key)
    if hit is not None:
        chk, full = hit
        if chk.base() < min_base:
            # what a call with this ``min_base`` returns: the terms without the ring
            return chk if not full else _Check(chk.fitness, chk.vfrac, chk.evidence, chk.rmse, _EMPTY, _EMPTY,
                                               _EMPTY, np.zeros(0, bool), chk.hidden, chk.seen_evidence)
        if full:
            return chk
    chk = _verify_pose(model, scene, T, min_base)
    # with a ring unless the ring was skipped for ``min_base`` (fewer than 5 visible points: no ring ever)
    memo[key] = (chk, chk.base() >= min_base or chk.evidence == 0.0)
    return chk


def _verify_pose(model: PreparedModel, scene: PreparedScene, T: np.ndarray, min_base: float = -np.inf) -> _Check:
    P = model.dense @ T[:3, :3].T + T[:3, 3]
    thr = 0.75 * model.step
    vis, zs, rr = _visible(model, scene, P, T)
    nvis = int(vis.sum())
    if nvis < 5:
        return _Check(0.0, 0.0, 0.0, 0.0, _EMPTY, _EMPTY, _EMPTY, np.zeros(0, bool))
    Pv = P[vis]
    if scene.occupied is not None and scene.occupied[2] >= 1.01 * thr:
        # the model points with no fine-scene point in reach are not queried (the tree would
        # return inf and the point count for them)
        d, nn = np.full(len(Pv), np.inf), np.full(len(Pv), len(scene.fine), dtype=np.intp)
        q = _may_be_near(scene.occupied, Pv)
        if q.any():
            d[q], nn[q] = scene.fine_tree.query(Pv[q], k=1, distance_upper_bound=thr)
    else:
        d, nn = scene.fine_tree.query(Pv, k=1, distance_upper_bound=thr)
    sup = d < thr
    viol = (~sup) & np.isfinite(zs[vis]) & (rr[vis] < zs[vis] - 2 * thr)
    n_hidden = int(np.count_nonzero((~sup) & np.isfinite(zs[vis]) & (rr[vis] > zs[vis] + 2 * thr)))
    hidden = n_hidden / nvis
    # a pose that shows only a sliver of the model is weak evidence however well it fits
    evidence = min(1.0, nvis / (0.5 * model.view_fraction * len(P)))
    seen_ev = min(1.0, (nvis - n_hidden) / (0.5 * model.view_fraction * len(P)))
    rmse = float(np.sqrt(np.mean(d[sup] ** 2))) if sup.any() else 0.0
    fitness, vfrac = float(sup.mean()), float(viol.mean())
    if max(0.0, fitness - 4.0 * vfrac) * evidence < min_base:
        return _Check(fitness, vfrac, evidence, rmse, _EMPTY, _EMPTY, _EMPTY, np.zeros(0, bool), hidden, seen_ev)
    explained, loose, smooth = _ring(model, scene, P, thr, T)
    hit = np.zeros(len(scene.fine), dtype=bool)
    hit[nn[sup]] = True
    chk = _Check(fitness, vfrac, evidence, rmse, np.flatnonzero(hit), explained, loose, smooth, hidden, seen_ev)
    if log.isEnabledFor(logging.DEBUG):
        log.debug("verify: fitness %.3f violations %.3f clutter %.3f evidence %.3f -> %.3f",
                  chk.fitness, chk.vfrac, chk.clutter(), evidence, chk.score())
    return chk


@dataclass(eq=False)
class _Candidate:
    """A refined hypothesis with its verification (pool shared by all search rounds)."""

    T: np.ndarray
    method: str
    chk: _Check
    centre: np.ndarray


class _Selection:
    """Greedy, conflict-aware choice of instances from the candidate pool: the scene points of
    accepted instances count as explained when the others' clutter term is evaluated, so a true
    instance lying against another is not penalised for its neighbour's surface."""

    def __init__(self, model: PreparedModel, scene: PreparedScene, params: RecognitionParams, limit: int):
        self.model, self.scene, self.params, self.limit = model, scene, params, limit
        self.claimed_fine = np.zeros(len(scene.fine), dtype=bool)
        self.claimed = np.zeros(len(scene.all_points), dtype=bool)
        self.claimed_solid = np.zeros(len(scene.all_points), dtype=bool)   # by those not surface pieces
        self.accepted: list[_Candidate] = []
        self._overlaps: dict = {}      # pose pair (bytes of both) -> _overlap's answer
        self._inside: dict = {}        # pose pair -> _solid_inside's answer

    def conflicts(self, c: _Candidate, others) -> bool:
        """Same instance as one of ``others``: its explained points already 30% claimed, or its
        centre within 15% of the diameter (also merges the equivalent poses of symmetric parts)."""
        for o in others:
            if np.linalg.norm(c.centre - o.centre) < 0.15 * self.model.diameter:
                return True
        sup = c.chk.support
        return len(sup) == 0 or bool(self.claimed_fine[sup].mean() > 0.3)

    def _pair_conflict(self, a: _Candidate, b: _Candidate) -> bool:
        """Two candidates that cannot both be instances: the same place (centres within 15% of the
        diameter), the same scene evidence (more than 30% of the smaller support shared), more
        than half of one solid inside the other, or solids whose surfaces cut into each other
        (``_cut_into``) unless each holds on the scene evidence the other does not share."""
        if np.linalg.norm(a.centre - b.centre) < 0.15 * self.model.diameter:
            return True
        shared = np.intersect1d(a.chk.support, b.chk.support, assume_unique=True)
        if len(shared) > 0.3 * min(len(a.chk.support), len(b.chk.support)):
            return True
        if self._holds(a, len(shared)) and self._holds(b, len(shared)):
            # both hold on their own evidence: only a solid inside the other conflicts, so the
            # surfaces' cut-into test (``_cut_into`` both ways, most of ``_overlap``'s work) is
            # not needed for the answer
            return self._solid_inside(a, b)
        return self._overlap(a, b) >= 1

    def _holds(self, c: _Candidate, shared: int) -> bool:
        """``c`` passes ``min_score`` on its own evidence: its score without the clutter term,
        scaled by the share of its supporting scene points that another candidate does not
        explain too."""
        n = len(c.chk.support)
        return n > 0 and c.chk.base() * (1.0 - shared / n) >= self.params.min_score

    def _solid_inside(self, a: _Candidate, b: _Candidate) -> bool:
        """``_overlap(a, b) == 2`` (more than half of one solid inside the other), without the
        cut-into test when the pair is not cached yet; cached per pair of pose values."""
        key = (a.T.tobytes(), b.T.tobytes())
        hit = self._overlaps.get(key)
        if hit is not None:
            return hit == 2
        inside = self._inside.get(key)
        if inside is None:
            m = self.model
            inside = _interpenetrate(m, a.T, b.T) or _interpenetrate(m, b.T, a.T)
            self._inside[key] = self._inside[(key[1], key[0])] = inside
        return inside

    def _overlap(self, a: _Candidate, b: _Candidate) -> int:
        """0: apart; 1: surfaces cut into each other (``_cut_into`` either way); 2: more than
        half of one solid inside the other (``_interpenetrate``); cached per pair of pose values
        (a refined instance and the rival it came from, or a candidate and its copy, are one key)."""
        key = (a.T.tobytes(), b.T.tobytes())
        hit = self._overlaps.get(key)
        if hit is None:
            m = self.model
            if self._solid_inside(a, b):
                hit = 2
            else:
                hit = int(_cut_into(m, a.T, b.T) or _cut_into(m, b.T, a.T))
            self._overlaps[key] = self._overlaps[(key[1], key[0])] = hit
        return hit

    def accept(self, c: _Candidate):
        self.accepted.append(c)
        self.claimed_fine[c.chk.support] = True
        self.claimed[c.chk.explained] = True
        self.claimed_solid[excuse.excuses(c.chk)] = True

    def run(self, pool: list[_Candidate]) -> list[_Candidate]:
        """Accept instances from ``pool`` until none passes; returns the newly accepted.

        When no candidate passes on the claims so far, the one that passes once the surface of
        the other compatible candidates counts as explained is accepted tentatively (parts lying
        against each other, all still unexplained); ``prune`` later keeps it only when the
        instances actually accepted explain its surroundings."""
        ms = self.params.min_score
        new = []
        while len(self.accepted) < self.limit:
            free = [c for c in pool if c not in self.accepted and not self.conflicts(c, self.accepted)]
            scored = [(c.chk.score(self.claims_for(c)), c) for c in free]
            scored = [x for x in scored if x[0] >= ms]
            if not scored:
                scored = self._optimistic(free)
            if not scored:
                break
            c = max(scored, key=lambda x: x[0])[1]
            self.accept(c)
            new.append(c)
        return new

    def _optimistic(self, free: list[_Candidate]):
        """(score, candidate) of blocked candidates scored with the surface of every other free
        candidate that is not the same instance counted as explained."""
        ms = self.params.min_score
        blocked = sorted((c for c in free if c.chk.base() >= ms), key=lambda c: -c.chk.base())[:30]
        out = []
        for a in blocked:
            m = self.claims_for(a).copy()
            for b in free:
                if b is not a and not self._pair_conflict(a, b):
                    m[excuse.excuses(b.chk, a.chk)] = True
            s = a.chk.score(m)
            if s >= ms:
                out.append((s, a))
        return out

    def context(self, k: int, pool: list[_Candidate], free: list[_Candidate] | None = None) -> np.ndarray:
        """all_points counted as explained around the k-th accepted instance: the surface of the
        other accepted instances and of pool candidates that are neither one of them nor this
        instance (other plausible objects)."""
        a = self.accepted[k]
        if free is None:
            free = [c for c in pool if c not in self.accepted and not self.conflicts(c, self.accepted)]
        m = self.claimed_except(k)
        for b in free:
            if not self._pair_conflict(a, b):
                m[excuse.excuses(b.chk, a.chk)] = True
        return m

    def scores(self, pool: list[_Candidate]) -> list[float]:
        """Score of each accepted instance in its ``context``."""
        free = [c for c in pool if c not in self.accepted and not self.conflicts(c, self.accepted)]
        return [a.chk.score(self.context(k, pool, free)) for k, a in enumerate(self.accepted)]

    def prune(self, pool: list[_Candidate]) -> list[float]:
        """Drop, weakest first, accepted instances that fail on ``scores``; returns the scores of
        those kept."""
        while True:
            scores = self.scores(pool)
            bad = [k for k, s in enumerate(scores) if s < self.params.min_score]
            if not bad:
                return scores
            self.accepted.pop(min(bad, key=lambda k: scores[k]))
            self.reclaim()

    def reclaim(self):
        """Recompute the claims from the accepted instances' current poses."""
        self.claimed_fine[:] = False
        self.claimed[:] = False
        self.claimed_solid[:] = False
        for a in self.accepted:
            self.claimed_fine[a.chk.support] = True
            self.claimed[a.chk.explained] = True
            self.claimed_solid[excuse.excuses(a.chk)] = True

    def claimed_except(self, k: int) -> np.ndarray:
        """all_points explained by the accepted instances other than the k-th."""
        m = np.zeros(len(self.scene.all_points), dtype=bool)
        for j, c in enumerate(self.accepted):
            if j != k:
                m[excuse.excuses(c.chk, self.accepted[k].chk)] = True
        return m

    def claims_for(self, c: _Candidate) -> np.ndarray:
        """``claimed`` as it excuses ``c``'s clutter ring (``recognize_excuse``: without the
        points of the accepted pieces of a larger surface when ``c`` is one)."""
        return self.claimed_solid if excuse.surface_piece(c.chk) else self.claimed


def _interpenetrate(model: PreparedModel, T: np.ndarray, U: np.ndarray, frac: float = 0.5) -> bool:
    """Two placed solids that cannot both be instances: more than ``frac`` of the solid model at
    pose ``U`` lies inside the solid model at pose ``T`` (``_volume_inside``; mesh models only).
    A duplicate or a shifted copy of one part, or a part tiled from several false instances of a
    smaller model, overlaps itself this way; parts lying against each other do not, nor do parts
    whose surfaces only cut into each other a little (touching parts seen with noisy poses,
    synthetic piles generated without a collision test: up to 41% of the volume between two true
    instances at least half visible in the bench's generator)."""
    if not model.oriented:
        return False
    if np.linalg.norm((T[:3, :3] - U[:3, :3]) @ model.centre + T[:3, 3] - U[:3, 3]) > model.diameter:
        return False
    return _volume_inside(model, T, U) > frac


def _cut_into(model: PreparedModel, T: np.ndarray, U: np.ndarray, frac: float = 0.05) -> bool:
    """The surface of the model at pose ``U`` cuts into the solid at pose ``T``: more than
    ``frac`` of its samples lie deeper than one sampling step inside (behind the outward normal
    of the nearest model surface point; mesh models only). True of a copy shifted a fraction of
    its size into the other, but also of touching parts seen with noisy poses and of synthetic
    piles generated without a collision test (5-16% between true bunnies in the bench's
    generator), so ``_Selection`` takes it as a conflict only when the scene evidence does not
    carry both instances."""
    if not model.oriented:
        return False
    if np.linalg.norm((T[:3, :3] - U[:3, :3]) @ model.centre + T[:3, 3] - U[:3, 3]) > model.diameter:
        return False
    R = T[:3, :3].T @ U[:3, :3]
    q = model.points @ R.T + T[:3, :3].T @ (U[:3, 3] - T[:3, 3])   # points of U in T's model frame
    d, j = _dense_tree(model).query(q, k=1)
    deep = (d > model.step) & (np.einsum("ij,ij->i", q - model.dense[j], model.dense_normals[j]) < 0.0)
    return bool(deep.mean() > frac)


def _interior(model: PreparedModel):
    """The solid of a mesh model on a grid of half sampling steps in the model frame (built once
    per model): (occupancy bool grid, grid origin, cell size, centres of at most 1500 interior
    cells spread over the solid). A cell centre is inside when the outward normals of its six
    nearest dense model points all face away from it; where they disagree (near edges, or the
    coincident faces of a model built as a union of closed parts) the point-cloud winding number
    of the dense model decides (> 0.5 inside)."""
    hit = model._cache.get("interior")
    if hit is not None:
        return hit
    P, N = model.dense, model.dense_normals
    s = max(model.step / 2, model.diameter / 80)   # at most ~80 cells across (a small absolute sample_step)
    lo = P.min(0) - s
    shape = tuple(int(v) for v in np.ceil((P.max(0) + s - lo) / s).astype(int))
    ax = [lo[i] + s * (np.arange(shape[i]) + 0.5) for i in range(3)]
    g = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    _, j = _dense_tree(model).query(g, k=6)
    behind = np.einsum("ijk,ijk->ij", g[:, None, :] - P[j], N[j]) < 0.0
    inside = behind.all(1)
    amb = np.flatnonzero(behind.any(1) & ~inside)
    if len(amb):
        dk, _ = _dense_tree(model).query(P, k=9)
        area = np.pi * dk[:, 8] ** 2 / 8.0           # surface area per dense point
        c = np.einsum("ij,ij->i", P, N)
        rows = max(64, 4_000_000 // len(P))          # bounded temporaries (~32 MB each)
        for i in range(0, len(amb), rows):
            q = g[amb[i:i + rows]]
            r2 = np.maximum((q * q).sum(1)[:, None] + (P * P).sum(1)[None, :] - 2.0 * q @ P.T, 1e-12)
            w = ((c[None, :] - q @ N.T) * area / r2 ** 1.5).sum(1) / (4.0 * np.pi)
            inside[amb[i:i + rows]] = w > 0.5
    occ = inside.reshape(shape)
    cells = g[inside]
    if len(cells) > 1500:
        cells = cells[np.linspace(0, len(cells) - 1, 1500).round().astype(int)]
    hit = model._cache["interior"] = (occ, lo, s, cells)
    return hit


def _volume_inside(model: PreparedModel, T: np.ndarray, U: np.ndarray) -> float:
    """Share of the solid model at pose ``U`` that lies inside the solid model at pose ``T``
    (mesh models; 0 for models without outward normals)."""
    if not model.oriented:
        return 0.0
    occ, lo, s, cells = _interior(model)
    if len(cells) == 0:
        return 0.0
    R = T[:3, :3].T @ U[:3, :3]
    q = cells @ R.T + T[:3, :3].T @ (U[:3, 3] - T[:3, 3])
    ijk = np.floor((q - lo) / s).astype(np.int64)
    ok = ((ijk >= 0) & (ijk < np.asarray(occ.shape))).all(1)
    ijk = ijk[ok]
    return float(occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]].sum()) / len(cells)


def _same_pose(model: PreparedModel, T: np.ndarray, U: np.ndarray, dist: float, angle_deg: float) -> bool:
    c = np.linalg.norm(T[:3, :3] @ model.centre + T[:3, 3] - U[:3, :3] @ model.centre - U[:3, 3])
    cos = (np.trace(T[:3, :3].T @ U[:3, :3]) - 1) / 2
    return bool(c < dist * model.diameter and cos > np.cos(np.radians(angle_deg)))


def _near_any(model: PreparedModel, T: np.ndarray, poses: list, dist: float, angle_deg: float) -> bool:
    """``_same_pose`` of ``T`` and any of ``poses`` (4 x 4 each), at once."""
    if not poses:
        return False
    U = np.asarray(poses)
    # the same arithmetic, in the same order, as _same_pose
    c = np.linalg.norm(T[:3, :3] @ model.centre + T[:3, 3] - U[:, :3, :3] @ model.centre - U[:, :3, 3], axis=1)
    cos = (np.trace(T[:3, :3].T @ U[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    return bool(((c < dist * model.diameter) & (cos > np.cos(np.radians(angle_deg)))).any())


def recognize(model: PreparedModel, scene_points: np.ndarray | None = None, *,
              params: RecognitionParams | None = None, viewpoint=None,
              scene: PreparedScene | None = None, max_instances: int | None = None) -> list[Instance]:
    """Every instance of ``model`` in the scene (N x 3 metres in the scene frame), best first.

    Each instance carries ``T_scene_model`` (4 x 4), a confidence ``score`` in [0, 1], the
    ``fitness`` and the ICP ``rmse`` (metres). An empty list means nothing credible was found.
    Identical inputs give identical results (Open3D runs on one thread during the call)."""
    params = params or RecognitionParams()
    with open3d_threads(1), _WorkerPool(params.workers):   # Open3D's threaded plane fit / ICP differ run to run
        return _recognize(model, scene_points, params=params, viewpoint=viewpoint, scene=scene,
                          max_instances=max_instances)


def _recognize(model: PreparedModel, scene_points: np.ndarray | None = None, *,
               params: RecognitionParams | None = None, viewpoint=None,
               scene: PreparedScene | None = None, max_instances: int | None = None) -> list[Instance]:
    params = params or RecognitionParams()
    t0 = time.perf_counter()
    if scene is None:
        vp = viewpoint if viewpoint is not None else params.viewpoint
        scene = prepare_scene(scene_points, model, params=params, viewpoint=vp)
    for m in params.methods:
        if m not in METHODS:
            raise ValueError(f"unknown recognition method {m!r}; known: {', '.join(METHODS)}")
    scene.__dict__["_memo"] = (model, {})     # per-pose results of this call (_pose_memo)
    if scene_points is not None:
        scene.__dict__["_raw"] = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)   # (_fine_turns)
    try:
        return _search(model, scene, params, max_instances, t0)
    finally:
        scene.__dict__.pop("_memo", None)
        scene.__dict__.pop("_raw", None)


def _search(model: PreparedModel, scene: PreparedScene, params: RecognitionParams, max_instances: int | None,
            t0: float) -> list[Instance]:
    gen = {"ppf": _hypotheses_ppf, "fpfh": _hypotheses_fpfh, "shot": _hypotheses_shot}
    limit = max_instances if max_instances is not None else params.max_instances
    sel = _Selection(model, scene, params, limit)
    _icp_source(model)
    _dense_target(model)
    _dense_tree(model)
    pool: list[_Candidate] = []
    refined = _Marks()             # accepted candidates already given the fine ICP
    seen: list[np.ndarray] = []    # every pose refined so far
    tried = _Marks()               # candidates given the fine ICP as rivals
    rivals: dict = {}              # per decided instance (id -> (instance, its refined rivals))
    search = scene
    hyps = None                    # the previous round's hypotheses while its search set is unchanged
    memo: dict = {}                # their ICP results (per hypothesis), valid while ``hyps`` is
    for rnd in range(max(1, params.rounds)):
        if hyps is None:
            hyps = []
            memo = {}
            for m in params.methods:
                th = time.perf_counter()
                h = gen[m](model, search, params)
                if m == "ppf" and params.icp:   # faces seen face-on: no PPF peak at their pose
                    h = h + planar.plane_hypotheses(model, search, others=h)
                log.info("round %d %s: %d hypotheses in %.0f ms", rnd, m, len(h), 1000 * (time.perf_counter() - th))
                hyps.extend(h)
        tv = time.perf_counter()
        todo = []
        for key, (R, t, _, method) in enumerate(hyps):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            c = R @ model.centre + t
            if rnd and any(np.linalg.norm(c - a.centre) < 0.1 * model.diameter for a in sel.accepted):
                continue   # an instance accepted in an earlier round
            if rnd and _near_any(model, T, seen, 0.05, 5.0):
                continue   # refined and verified in an earlier round already
            todo.append((T, method, key))
        target = search if len(search.points) >= 10 else scene
        n_pool = len(pool)
        for T, chk, method in _refine_hypotheses(model, scene, target, todo, params, seen, memo):
            if chk.base() >= params.min_score:
                pool.append(_Candidate(T, method, chk, T[:3, :3] @ model.centre + T[:3, 3]))
        found_more = len(pool) > n_pool   # this round's own search found candidates
        log.info("round %d: verified %d hypotheses in %.0f ms", rnd, len(hyps), 1000 * (time.perf_counter() - tv))
        before = _Marks()
        before.mark_all(sel.accepted)
        sel.run(pool)
        if params.icp:
            _decide_rivals(model, scene, sel, pool, refined, tried, params.workers, rivals)
        sel.prune(pool)
        new = [c for c in sel.accepted if id(c) not in before]
        if not new or len(sel.accepted) >= limit:
            break
        if rnd and not found_more:
            # a later round whose own search on the unexplained points put no candidate in the
            # pool (its new instances came from earlier rounds' candidates) is not followed by
            # another search on a subset of those points (on the default, held-out and fresh
            # bench bins such a search never added an instance: identical results)
            break
        # next round searches what the instances found so far leave unexplained
        placed = np.concatenate([model.dense @ a.T[:3, :3].T + a.T[:3, 3] for a in sel.accepted])
        ptree = cKDTree(placed, balanced_tree=False)   # only its distances are used
        # bounded: a point farther than 1.5 steps only needs to be known as far (the unbounded
        # query walked the tree for every far point: ~0.45 s per round on a 640 x 480 nut scene)
        d, _ = ptree.query(search.points, k=1, distance_upper_bound=2.0 * model.step)
        rest = d > 1.5 * model.step
        if rest.sum() < max(20, 0.1 * len(model.points)):
            break
        if rest.all():
            continue   # the same search set: the hypotheses would be the same (the votes are deterministic)
        hyps = None
        search = PreparedScene(points=search.points[rest], normals=search.normals[rest],
                               tree=cKDTree(search.points[rest]), fine=scene.fine, fine_tree=scene.fine_tree,
                               viewpoint=scene.viewpoint, zbuf=scene.zbuf, all_points=scene.all_points,
                               all_normals=scene.all_normals, all_tree=scene.all_tree, backs=scene.backs)
    if params.icp and "ppf" in params.methods and len(sel.accepted) < limit:
        # pool candidates blocked by the surface of a neighbour the search missed, decided
        # again together with the candidates found for that surface
        extra, pairs = _clutter_hypotheses(model, scene, sel, pool, params, seen)
        if pairs:
            pool.extend(extra)
            sel.run(pairs)
            _decide_rivals(model, scene, sel, pool, refined, tried, params.workers, rivals)
            sel.prune(pool)
    acc = sel.accepted
    if params.icp:
        for a in acc:
            if id(a) not in refined:
                a.T = _refine_fine(model, scene, a.T)
                a.chk = _verify(model, scene, a.T)
                a.centre = a.T[:3, :3] @ model.centre + a.T[:3, 3]
    # final scores with the other instances' surface explained
    sel.reclaim()
    if params.icp:
        _final_rivals(model, scene, sel, pool, rivals)
    scores = sel.prune(pool)
    if params.icp and acc:
        _fine_turns(model, scene, acc, params.workers)
    out = [Instance(a.T, s, a.chk.fitness, a.chk.rmse, a.method, len(a.chk.support), a.chk.vfrac)
           for a, s in zip(acc, scores)]
    out.sort(key=lambda x: -x.score)
    log.info("recognize: %d instances in %.0f ms", len(out), 1000 * (time.perf_counter() - t0))
    return out


def _fine_turns(model: PreparedModel, scene: PreparedScene, acc: list[_Candidate], workers: int = 1) -> None:
    """The last word on a near-symmetric part's turn, from the scene as given (not the sampled
    one: a key, a hole or a keyway is often no wider than the sampling step) and the model's
    surface at a sixth of the step (``recognize_roll``). A part with a near-continuous symmetry
    (a solid of revolution with a key, a flat or a notch: ``roll_axis``) gets, per instance, the
    roll about its axis that the scene points in the feature's band support best (``roll_pose``);
    a part with discrete ones (a gear's tooth turns and flips) the turn that the scene points
    near the features support best (``best_turn``). The instance's pose and check follow, its
    context score is kept (the turn moves only the features, which the score hardly sees)."""
    S = _near_symmetries(model)
    if len(S) == 0:
        return
    axes, mid = _model_box(model)
    axis = roll.roll_axis(model, axes, mid)
    feat = None if axis else roll.turn_features(model, S)
    if not axis and not feat:
        return
    P = scene.__dict__.get("_raw")
    P = scene.fine if P is None else P
    if axis:
        b, reach = roll.band_ball(axis)
        roll.roll_tree(model, axis)
    else:
        b, reach = model.centre, _model_radius(model) + model.step
        roll.feature_trees(model, feat)
    C = np.array([a.T[:3, :3] @ b + a.T[:3, 3] for a in acc])
    P = P[np.all((P >= C.min(0) - reach) & (P <= C.max(0) + reach), axis=1)]
    P = P[np.argsort(P[:, 0], kind="stable")]

    def one(k):
        lo, hi = np.searchsorted(P[:, 0], [C[k, 0] - reach, C[k, 0] + reach])
        near = P[lo:hi][((P[lo:hi] - C[k]) ** 2).sum(1) < reach * reach]
        if axis:
            res = roll.roll_pose(model, acc[k].T, near, axis, eye=scene.viewpoint)
            return None if res is None else res[0]
        res = roll.best_turn(model, acc[k].T, near, S, feat, eye=scene.viewpoint)
        return None if res is None else acc[k].T @ S[res[0]]

    for a, T in zip(acc, _map(one, list(range(len(acc))), workers)):
        if T is not None:
            a.T = T
            a.chk = _verify(model, scene, a.T)
            a.centre = a.T[:3, :3] @ model.centre + a.T[:3, 3]


def _refine_hypotheses(model: PreparedModel, scene: PreparedScene, target: PreparedScene, todo: list,
                       params: RecognitionParams, seen: list, memo: dict | None = None) -> list:
    """ICP and verification of the hypotheses ``todo`` ((T, method, key) each), on
    ``params.workers`` threads; returns (T, check, method) of those verified, in the order of
    ``todo``, and appends every refined pose to ``seen``. A hypothesis that puts fewer than 15%
    of the model points within 1.5 sampling steps of the scene is not refined. ``memo`` holds
    the ICP stages' results per ``key`` (the same hypothesis, target and scene give the same
    results: a round that reuses the previous round's hypotheses on the same search set takes
    them from there instead of running them again).

    After the coarse ICP stage a hypothesis is dropped when it is hopeless or a repeat: fewer
    than ``0.5 * min_score * view_fraction`` of the model points have a search point within the
    stage's distance (a verified pose needs ``min_score`` of at least half a good view's surface
    explained), or it converged to the pose of an earlier hypothesis of this round (within 2% of
    the diameter and 2 deg), so the fine stage and the verification run once per pose."""
    def on_scene(T):
        # cheap pre-check before ICP: some model points must land on the scene (at least 15%:
        # counted over a quarter of the points at a time, so a hypothesis on the scene passes
        # after the first quarter or two; the same answer as counting them all)
        Q = model.points @ T[:3, :3].T + T[:3, 3]
        hits, part = 0, max(1, -(-len(Q) // 4))
        for i in range(0, len(Q), part):
            d, _ = scene.all_tree.query(Q[i:i + part], k=1, distance_upper_bound=1.5 * model.step)
            hits += int(np.count_nonzero(d < np.inf))
            if hits / len(Q) >= 0.15:      # np.mean(d < inf) >= 0.15 over all of them
                return True
        return False

    memo = {} if memo is None else memo

    def cached(stage, fn):
        def run(h):
            k = (stage, h[-1])
            if k not in memo:
                memo[k] = fn(h)
            return memo[k]
        return run

    if not params.icp:
        out = _map(cached("verify", lambda h: (h[0], _verify(model, scene, h[0], min_base=params.min_score), h[1])
                          if on_scene(h[0]) else None), todo, params.workers)
        out = [x for x in out if x is not None]
        seen.extend(T for T, _, _ in out)
        return out

    def coarse(h):
        if not on_scene(h[0]):
            return None
        tgt = _icp_target(model, target, h[0])
        if tgt is None:
            return h[0], None, None
        T, fit = _icp_stage(model, tgt, h[0], 0, scene.viewpoint)
        return T, fit, tgt

    min_fit = 0.5 * params.min_score * model.view_fraction
    fine_todo, poses = [], []
    for res, (_, method, key) in zip(_map(cached("coarse", coarse), todo, params.workers), todo):
        if res is None:
            continue
        T, fit, tgt = res
        seen.append(T)
        if fit is not None and (fit < min_fit or _near_any(model, T, poses, 0.02, 2.0)):
            continue
        poses.append(T)
        fine_todo.append((T, tgt, method, key))

    def fine(job):
        T, tgt, method, _ = job
        if tgt is not None:
            for stage in range(1, len(_ICP_STAGES)):
                T, _ = _icp_stage(model, tgt, T, stage, scene.viewpoint)
        return T, _verify(model, scene, T, min_base=params.min_score), method

    out = _map(cached("fine", fine), fine_todo, params.workers)
    seen.extend(T for T, _, _ in out)
    return out


def _shifted(model: PreparedModel, scene: PreparedScene, c: _Candidate) -> _Candidate:
    """The best of ICP restarts from ``c`` shifted by two sampling steps along the model's
    principal axes: a pose that slid along a flat face (its free-space violations show it) is
    pulled back where the coarse ICP stalled."""
    best, best_s = c, c.chk.base()
    for ax in _model_axes(model) @ c.T[:3, :3].T:
        for sgn in (-2.0, 2.0):
            T = c.T.copy()
            T[:3, 3] += sgn * model.step * ax
            T = _icp(model, scene, T)
            chk = _verify(model, scene, T, min_base=best_s + 0.02)
            if chk.base() > best_s + 0.02:
                best, best_s = _Candidate(T, c.method, chk, T[:3, :3] @ model.centre + T[:3, 3]), chk.base()
    return best


def _model_axes(model: PreparedModel) -> np.ndarray:
    """Principal axes of the sampled model (rows, model frame)."""
    if "axes" not in model._cache:
        model._cache["axes"] = np.linalg.svd(model.points - model.centre, full_matrices=False)[2]
    return model._cache["axes"]


def _model_box(model: PreparedModel):
    """Edge directions (rows) and centre of the model's minimal box: a CAD part's symmetry axes."""
    if "box" not in model._cache:
        from cellctl.vision.measure import caliper_box, pca_box

        try:
            box = caliper_box(model.points, max_faces=100)
        except (QhullError, ValueError):      # a flat model (a plate's single face) has no 3D hull
            box = pca_box(model.points)
        model._cache["box"] = (box.axes.T.copy(), box.centre.copy())
    return model._cache["box"]


def _half_turns(model: PreparedModel, scene: PreparedScene, c: _Candidate) -> list[_Candidate]:
    """Half turns of a complete model about its principal axes that explain the scene about as
    well as ``c`` (a part seen from an almost symmetric side), refined by ICP, as rivals. Near-equal
    means within 0.03 of ``c`` as scored, or with the model points hidden behind other scene
    surface left out (``_Check.seen_gain``)."""
    axes, mid = _model_box(model)
    floor = c.chk.base() - 0.03
    seen_floor = c.chk.base() + c.chk.seen_gain() - 0.03

    def near_equal(chk):
        return chk.base() >= floor or chk.base() + chk.seen_gain() >= seen_floor

    out = []
    for a in axes:
        F = np.eye(4)
        F[:3, :3] = 2.0 * np.outer(a, a) - np.eye(3)      # rotation by pi about a through mid
        F[:3, 3] = mid - F[:3, :3] @ mid
        T = c.T @ F
        b0 = _verify(model, scene, T, min_base=np.inf).base()
        if b0 < c.chk.base() - 0.1:
            continue
        T1 = _icp(model, scene, T)
        chk = _verify(model, scene, T1, min_base=floor)
        if near_equal(chk):     # decided after the fine refinement
            out.append(_Candidate(T1, c.method, chk, T1[:3, :3] @ model.centre + T1[:3, 3]))
        if chk.base() < b0:
            # the hypothesis ICP (search set, planes removed) slid the turn off, its hidden side
            # pulled by neighbouring surfaces: the fine ICP of the dense model's camera-facing
            # surface on the scene around the turn may hold it where it is (a rival too)
            T2 = _refine_fine(model, scene, T)
            chk2 = _verify(model, scene, T2, min_base=floor)
            if chk2.base() > chk.base() and near_equal(chk2):
                out.append(_Candidate(T2, c.method, chk2, T2[:3, :3] @ model.centre + T2[:3, 3]))
    return out


def _axis_turn(a: np.ndarray, th: float) -> np.ndarray:
    """Rotation by ``th`` (radians) about the unit axis ``a``."""
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * K @ K


_SELF_FIT = 0.85      # share of the model surface a turn must map onto the surface to be a near-symmetry
_SELF_GAP = 14.0      # degrees: near-symmetric turns kept at least this far apart (and from the identity)


def _near_symmetries(model: PreparedModel) -> np.ndarray:
    """Turns of the model that map its surface (nearly) onto itself, K x 4 x 4 in the model frame:
    a gear turned by one tooth or flipped, a nut by a sixth turn, a shaft rolled about its axis
    (its only asymmetric feature, a key or a hole, decides). Turns about each edge direction of
    the minimal box through its centre, alone and composed with the half turn about the next
    edge, on a 2-degree grid; a turn counts when ``_SELF_FIT`` of a sample of the dense model
    lands within half a sampling step of the model surface. Of those, the best fitting ones (least
    mean distance) at least ``_SELF_GAP`` degrees from the identity and from each other are kept
    and made exact by the model's ICP onto itself (a continuous symmetry gives grid turns about
    that far apart; the fine ICP of the instance closes the rest). Cached on the model (and in
    ``save_model``'s file)."""
    hit = model._cache.get("near_sym")
    if hit is not None:
        return hit
    axes, mid = _model_box(model)
    tree = _dense_tree(model)
    rng = np.random.default_rng(0)
    Q = model.dense[rng.choice(len(model.dense), min(400, len(model.dense)), replace=False)] - mid
    cands, fits = [], []
    ths = np.radians(np.arange(0.0, 360.0, 2.0))
    for i, a in enumerate(axes):
        b = axes[(i + 1) % 3]
        F = 2.0 * np.outer(b, b) - np.eye(3)
        for flip in (False, True):
            for th in ths:
                R = _axis_turn(a, th)
                if flip:
                    R = R @ F
                d, _ = tree.query(Q @ R.T + mid, k=1, distance_upper_bound=0.5 * model.step)
                if float(np.mean(d < 0.5 * model.step)) >= _SELF_FIT:
                    cands.append(R)
                    # ranked by the mean distance (capped): the centre of a peak, not its rim
                    fits.append(float(np.minimum(d, 0.5 * model.step).mean()))
    kept = [np.eye(3)]
    cos_gap = np.cos(np.radians(_SELF_GAP))
    for k in np.argsort(np.asarray(fits), kind="stable"):
        R = cands[k]
        if all((np.trace(U.T @ R) - 1.0) / 2.0 < cos_gap for U in kept):
            kept.append(R)
    o3d = _o3d()
    reg = o3d.pipelines.registration
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.dense))
    tgt.normals = o3d.utility.Vector3dVector(model.dense_normals)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.dense))
    out = np.zeros((len(kept) - 1, 4, 4))
    for k, R in enumerate(kept[1:]):
        F = np.eye(4)
        F[:3, :3], F[:3, 3] = R, mid - R @ mid
        # the grid turn made exact: the model's point-to-plane ICP onto itself from it
        res = reg.registration_icp(src, tgt, 0.5 * model.step, F, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=30))
        G = np.asarray(res.transformation)
        # kept when it moved the turn by less than the grid's spacing (a turn of a continuous
        # symmetry, a shaft's roll, slides on towards the feature; the grid turn is kept)
        near = (np.trace(G[:3, :3].T @ R) - 1.0) / 2.0 > np.cos(np.radians(2.0))
        out[k] = G if near and np.linalg.norm(G[:3, :3] @ mid + G[:3, 3] - mid) < model.step else F
    # two grid turns the ICP took to the same turn are one
    keep: list[int] = []
    for k in range(len(out)):
        if all((np.trace(out[j][:3, :3].T @ out[k][:3, :3]) - 1.0) / 2.0 < cos_gap for j in keep) \
                and (np.trace(out[k][:3, :3]) - 1.0) / 2.0 < cos_gap:
            keep.append(k)
    out = out[keep]
    model._cache["near_sym"] = out
    if len(out) and not roll.roll_axis(model, axes, mid):   # rolls of a near-continuous symmetry?
        roll.turn_features(model, out)     # where the turns differ (_fine_turns)
    return out


def _symmetry_cost(model: PreparedModel, scene: PreparedScene, poses: list) -> np.ndarray:
    """Per pose of ``poses`` (one instance turned by near-symmetries of the model), the sum over
    the fine-scene points around the instance of their squared point-to-plane distance to the
    placed model's surface, capped at one sampling step. The poses share the symmetric bulk of
    the surface, so the points there cost each pose about the same, noise included; the sums
    differ by what the symmetry-breaking features (a hole, a keyway, a key) explain: the scene
    seen into a hole where a wrong pose has material, material where it has the hole."""
    # a pose's cost depends only on the points around ``poses[0]`` and on the pose: the costs
    # are kept per (first pose, pose) for the ``recognize`` call (``_pose_memo``), since the
    # rival decisions score the kept pose and its turns again
    memo = _pose_memo(model, scene, "symmetry_cost")
    head = poses[0].tobytes()
    keys = [head + T.tobytes() for T in poses]
    if memo is not None and all(k in memo for k in keys):
        return np.array([memo[k] for k in keys])
    c = poses[0][:3, :3] @ model.centre + poses[0][:3, 3]
    idx = np.asarray(scene.fine_tree.query_ball_point(c, r=_model_radius(model) + model.step), dtype=np.int64)
    out = np.zeros(len(poses))
    if len(idx) == 0:
        return out
    Q = scene.fine[idx]
    cap = model.step
    tree = _dense_tree(model)
    for k, T in enumerate(poses):
        if memo is not None and keys[k] in memo:
            out[k] = memo[keys[k]]
            continue
        q = (Q - T[:3, 3]) @ T[:3, :3]
        e = np.full(len(q), cap)
        # only the points in the dense model's box grown by the cap can be nearer than the cap
        # (``_in_box``; the others cost the cap, as the tree's empty answer gave them)
        box = _in_box(model, q, cap)
        if box.any():
            qb = q[box]
            d, j = tree.query(qb, k=1, distance_upper_bound=cap)
            ok = j < len(model.dense)
            eb = np.full(len(qb), cap)
            eb[ok] = np.minimum(np.abs(np.einsum("ij,ij->i", qb[ok] - model.dense[j[ok]],
                                                 model.dense_normals[j[ok]])), cap)
            e[box] = eb
        out[k] = float((e * e).sum()) / (cap * cap)
        if memo is not None:
            memo[keys[k]] = out[k]
    return out


_SYM_MARGIN = 1.5   # symmetry cost (points at the cap) a near-symmetric turn must save to be kept instead


def _symmetric_turn(model: PreparedModel, scene: PreparedScene, T: np.ndarray):
    """The instance at ``T`` turned by the near-symmetry of the model whose pose the scene
    supports best (``_symmetry_cost`` lower by more than ``_SYM_MARGIN``), refined and verified:
    (T, check), or None when no turn is that much better."""
    S = _near_symmetries(model)
    if len(S) == 0:
        return None
    cost = _symmetry_cost(model, scene, [T] + [T @ F for F in S])
    k = int(np.argmin(cost))
    if k == 0 or cost[0] - cost[k] <= _SYM_MARGIN:
        return None
    T1 = _refine_fine(model, scene, T @ S[k - 1])
    return T1, _verify(model, scene, T1)


def _is_turn(model: PreparedModel, T: np.ndarray, U: np.ndarray) -> bool:
    """Whether pose ``U`` is pose ``T`` turned by one of the model's near-symmetries (within 5
    degrees and 5% of the diameter)."""
    for F in _near_symmetries(model):
        if _same_pose(model, T @ F, U, 0.05, 5.0):
            return True
    return False


def _prefer_symmetric(model: PreparedModel, scene: PreparedScene, done: list, w: int, idx: list) -> int:
    """Among the rivals ``idx`` within ``_TIE`` of the kept pose ``done[w]`` that are its turns by a
    near-symmetry of the model, the one the symmetry-breaking features support (``_symmetry_cost``
    lower than the kept pose's by more than ``_SYM_MARGIN``; the lowest) is kept instead."""
    if len(done) < 2 or len(_near_symmetries(model)) == 0:
        return w
    Tw = done[w][1]
    turns = [i for i in idx if i != w and done[i][0] >= done[w][0] - _TIE
             and _is_turn(model, Tw, done[i][1])]
    if not turns:
        return w
    cost = _symmetry_cost(model, scene, [Tw] + [done[i][1] for i in turns])
    k = int(np.argmin(cost))
    if k == 0 or cost[0] - cost[k] <= _SYM_MARGIN:
        return w
    return turns[k - 1]


_TIE = 0.05   # scores of one instance's rival poses this close are decided by the scene points they explain


def _model_radius(model: PreparedModel) -> float:
    """Largest distance of a dense model point from the model centre (metres)."""
    r = model._cache.get("radius")
    if r is None:
        r = model._cache["radius"] = float(np.sqrt(((model.dense - model.centre) ** 2).sum(1).max()))
    return r


def _explained_fine(model: PreparedModel, scene: PreparedScene, T: np.ndarray) -> np.ndarray:
    """Fine-scene indices (sorted) with a point of the model placed at ``T`` within half a
    sampling step among their 8 nearest model points, on a face turned towards the camera: the
    scene points that pose accounts for. Points the model's own visibility test calls hidden
    count too: a sliver of a part seen past an edge of its near side is within that test's
    tolerance."""
    # a pure function of the pose: kept per pose for the call (``_pose_memo``; the rival
    # decisions and the final re-decision break the ties of the same poses again)
    memo = _pose_memo(model, scene, "explained")
    key = T.tobytes()
    if memo is not None and key in memo:
        return memo[key]
    c = T[:3, :3] @ model.centre + T[:3, 3]
    cand = np.sort(np.asarray(scene.fine_tree.query_ball_point(c, r=_model_radius(model) + model.step),
                              dtype=np.int64))
    if len(cand) == 0:
        return cand
    q = (scene.fine[cand] - T[:3, 3]) @ T[:3, :3]
    # points outside the dense model's box grown by half a step have no model point in reach
    # (``_in_box``): not queried, the tree's empty answer (index len(dense)) written for them
    box = _in_box(model, q, 0.5 * model.step)
    jk = np.full((len(q), 8), len(model.dense), dtype=np.intp)
    if box.any():
        _, jk[box] = _dense_tree(model).query(q[box], k=8, distance_upper_bound=0.5 * model.step)
    ok = jk < len(model.dense)
    if scene.viewpoint is not None:
        front = _facing(model.dense, model.dense_normals, T, scene.viewpoint)
        ok &= front[np.where(ok, jk, 0)]
    out = cand[ok.any(1)]
    if memo is not None:
        memo[key] = out
    return out


def _far_from(model: PreparedModel, scene: PreparedScene, idx: np.ndarray, T: np.ndarray) -> int:
    """How many of the fine-scene points ``idx`` lie farther than one sampling step from the
    model placed at ``T`` (any face)."""
    if len(idx) == 0:
        return 0
    d, _ = _dense_tree(model).query((scene.fine[idx] - T[:3, 3]) @ T[:3, :3], k=1,
                                    distance_upper_bound=model.step)
    return int(np.isinf(d).sum())


def _break_tie(model: PreparedModel, scene: PreparedScene, done: list, w: int) -> int:
    """Index of the pose kept among one instance's rivals ``done`` ((score, T, check, method)
    each; ``w`` the best scored). Rivals within ``_TIE`` of the best score fit the scene equally
    well (a flat part turned about its face normal, its features hidden behind it); each is
    credited with the scene points it accounts for that lie off the best pose's surface
    altogether (farther than one sampling step: a sliver of a hidden feature showing past an
    edge, not the noise-level differences along the outline), net of the converse, as a share of
    the best pose's explained points; a rival whose score plus that share beats the best score
    wins when the net count exceeds 2 points (the largest margin of those that do).

    Scored with the model points hidden behind other scene surface left out of every pose
    (``_Check.seen_gain``: the camera could not see them; a part whose features face the camera
    behind a neighbour loses fitness there that its turn, the features tucked behind itself,
    does not), a rival within ``_TIE`` whose evidence is one-sided (more than 2 scene points
    off the best pose's surface, at most 2 the other way) wins on the same margin."""
    Tw = done[w][1]
    seen = [d[0] + d[2].seen_gain() for d in done]
    ties = [i for i in range(len(done)) if i != w
            and max(done[i][0] - done[w][0], seen[i] - seen[w]) >= -_TIE
            and not _same_pose(model, done[i][1], Tw, 0.01, 1.0)]
    if not ties:
        return w
    ew = _explained_fine(model, scene, Tw)
    best, best_m = w, 0.0
    for i in ties:
        Ti = done[i][1]
        ei = _explained_fine(model, scene, Ti)
        plus = _far_from(model, scene, np.setdiff1d(ei, ew, assume_unique=True), Tw)
        minus = _far_from(model, scene, np.setdiff1d(ew, ei, assume_unique=True), Ti)
        gain = plus - minus
        if gain <= 2:
            continue
        lead = done[i][0] - done[w][0]
        if minus <= 2:
            lead = max(lead, seen[i] - seen[w])
        m = lead + gain / max(len(ew), 1)
        if m > best_m:
            best, best_m = i, m
    return best


class _Marks(dict):
    """A set of candidates by ``id``, holding the candidates (an ``id`` names one object only while
    it lives: a freed candidate's id may be given to a new one, which would then count as marked)."""

    def mark(self, c) -> None:
        self[id(c)] = c

    def mark_all(self, cs) -> None:
        for c in cs:
            self[id(c)] = c


def _decide_rivals(model: PreparedModel, scene: PreparedScene, sel: _Selection, pool: list[_Candidate],
                   refined: _Marks, tried: _Marks, workers: int = 1, rivals: dict | None = None):
    """Near-equal alternatives of the accepted instances (a flip of an almost symmetric part, a
    pose slid along a face) are re-decided after the fine refinement: the pose with the best
    score in the instance's context (taken before any of them moves) is kept. Each alternative
    is refined once, each instance once; the instances are decided on ``workers`` threads.
    ``rivals`` keeps, per decided instance (by ``id``, with the instance), its refined rivals."""
    rivals = {} if rivals is None else rivals
    jobs = []
    # pool candidates compatible with every accepted instance (``context``'s default), once
    free = [c for c in pool if c not in sel.accepted and not sel.conflicts(c, sel.accepted)]
    for k in range(len(sel.accepted)):
        best = sel.accepted[k]
        claimed = sel.context(k, pool, free)
        ref_score = best.chk.score(claimed)
        alts = [c for c in pool if id(c) not in tried and c is not best and c not in sel.accepted
                and np.linalg.norm(c.centre - best.centre) < 0.5 * model.diameter
                and sel._pair_conflict(c, best) and c.chk.score(claimed) > ref_score - 0.1]
        if id(best) in refined and not alts:
            continue
        alts = sorted(alts, key=lambda c: -c.chk.score(claimed))[:3]
        tried.mark_all(alts)
        jobs.append((k, best, claimed, alts, id(best) not in refined))
    _model_box(model)
    _near_symmetries(model)
    _model_axes(model)

    def decide(job):
        k, best, claimed, alts, fresh = job
        if fresh and model.oriented:
            alts = alts + _half_turns(model, scene, best)
        if fresh and best.chk.vfrac > 0.02:
            moved = _shifted(model, scene, best)
            if moved is not best:
                alts = alts + [moved]
        done = []
        for alt in [best] + alts:
            if id(alt) in refined:
                T, chk = alt.T, alt.chk
            else:
                T = _refine_fine(model, scene, alt.T)
                chk = _verify(model, scene, T)
            done.append((chk.score(claimed), T, chk, alt.method))
        w = _choose_rival(model, scene, done)
        if fresh and len(_near_symmetries(model)):
            # the near-symmetric turn of the kept pose that its symmetry-breaking features support
            turned = _symmetric_turn(model, scene, done[w][1])
            if turned is not None:
                done.append((turned[1].score(claimed), turned[0], turned[1], done[w][3]))
                w = _choose_rival(model, scene, done)
        _, T, chk, method = done[w]
        return k, _Candidate(T, method, chk, T[:3, :3] @ model.centre + T[:3, 3]), done

    for k, win, done in _map(decide, jobs, workers):
        prev = rivals.get(id(sel.accepted[k]))
        if prev is not None and prev[0] is sel.accepted[k]:
            # rivals decided in an earlier round stay rivals of the instance
            done = done + [d for d in prev[1] if not any(_same_pose(model, d[1], e[1], 0.01, 1.0) for e in done)]
        sel.accepted[k] = win
        refined.mark(win)
        tried.mark(win)
        rivals[id(win)] = (win, done)
    sel.reclaim()   # the claims follow the refined poses


def _choose_rival(model: PreparedModel, scene: PreparedScene, done: list) -> int:
    """Index of the pose kept among one instance's refined rivals ``done`` ((score, T, check,
    method) each, scored in the instance's context): the best score, a pose through a back plane
    losing to a near-equal one that is not, then the tie-break on the scene points explained."""
    w = max(range(len(done)), key=lambda i: done[i][0])   # the first of equal scores
    idx = list(range(len(done)))
    if scene.backs and len(done) > 1:
        # a pose reaching into the floor the scene stands on loses to a near-equal rival
        # that does not (a tilted plate seen from its plain face, turned about the face
        # normal: its boss then points into the floor); such rivals take no part in the tie
        inside = [_through_back(model, scene, d[1]) for d in done]
        out = [i for i in idx if not inside[i]]
        if inside[w] and any(done[i][0] >= done[w][0] - _TIE for i in out):
            w = max(out, key=lambda i: done[i][0])
        if not inside[w]:
            idx = out
    w = idx[_break_tie(model, scene, [done[i] for i in idx], idx.index(w))]
    return _prefer_symmetric(model, scene, done, w, idx)


def _clutter_hypotheses(model: PreparedModel, scene: PreparedScene, sel: _Selection, pool: list[_Candidate],
                        params: RecognitionParams, seen: list, max_blocked: int = 4,
                        max_refs: int = 40, max_hyps: int = 8) -> tuple[list, list]:
    """Candidates for the unexplained surface that blocks pool candidates. A candidate that passes
    without the clutter term but not with it (its ring continues smoothly into scene surface that
    no instance explains) may lie against a neighbour the search missed: each part's surface
    counts as clutter for the other, and the tentative acceptance of ``_Selection.run`` needs both
    in the pool. PPF votes from the search-set points on that surface (at most ``max_refs`` per
    blocked candidate, the ``max_blocked`` best), refined and verified like a round's hypotheses.
    Returns (the new candidates: base >= min_score, not a pose of the pool; the candidates to
    decide again: the blocked ones whose blocking surface a new candidate explains at least half
    of, with the new candidates, or none)."""
    ms = params.min_score
    free = [c for c in pool if c not in sel.accepted and not sel.conflicts(c, sel.accepted)]
    blocked = []
    for c in sorted(free, key=lambda c: -c.chk.base()):
        if c.chk.base() < ms or c.chk.score(sel.claimed) >= ms:
            continue
        if any(np.linalg.norm(c.centre - b.centre) < 0.15 * model.diameter for b in blocked):
            continue
        blocked.append(c)
        if len(blocked) >= max_blocked:
            break
    if not blocked:
        return [], []
    table = model.ppf_table(signed=model.oriented and scene.viewpoint is not None)
    refs, blocking = [], []
    for c in blocked:
        lz = c.chk.loose[c.chk.smooth & ~sel.claimed[c.chk.loose]]
        blocking.append(lz)
        if len(lz) < 5:
            continue
        d, _ = cKDTree(scene.all_points[lz]).query(scene.points, k=1, distance_upper_bound=model.step)
        r = np.flatnonzero(d < model.step)
        if len(r) > max_refs:
            r = r[np.linspace(0, len(r) - 1, max_refs).astype(int)]
        refs.append(r)
    if not refs:
        return [], []
    refs = np.unique(np.concatenate(refs))
    R, t, v = ppf.vote(table, scene.points, scene.normals, refs, tree=scene.tree, peaks_per_ref=1)
    if len(v) == 0:
        return [], []
    cl = ppf.cluster_poses(R, t, v, model.centre, dist_thresh=0.1 * model.diameter,
                           angle_thresh=np.radians(25), max_clusters=4 * params.max_hypotheses)
    todo = []
    for key, (Ri, ti, _) in enumerate(_diverse(cl, model, max_hyps)):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Ri, ti
        if _near_any(model, T, seen, 0.05, 5.0):
            continue
        todo.append((T, "ppf", ("clutter", key)))
    out = []
    for T, chk, method in _refine_hypotheses(model, scene, scene, todo, params, seen):
        if chk.base() >= ms and not any(_same_pose(model, T, c.T, 0.02, 2.0) for c in pool + out):
            out.append(_Candidate(T, method, chk, T[:3, :3] @ model.centre + T[:3, 3]))
    # the blocked candidates whose blocking surface a new candidate explains (at least half of it)
    pairs = []
    for c, lz in zip(blocked, blocking):
        if len(lz) >= 5 and any(np.isin(lz, e.chk.explained).mean() >= 0.5 for e in out):
            pairs.append(c)
    return out, (pairs + out if pairs else [])


def _final_rivals(model: PreparedModel, scene: PreparedScene, sel: _Selection, pool: list[_Candidate],
                  rivals: dict) -> None:
    """Each instance's rivals decided again in the final context (every other instance found):
    an instance decided in an early round was scored among neighbours not yet found, whose
    surface then counted as clutter for one rival more than for another. A rival that would
    conflict with another instance, or score below ``min_score``, is not taken."""
    free = [c for c in pool if c not in sel.accepted and not sel.conflicts(c, sel.accepted)]
    changed = False
    for k in range(len(sel.accepted)):
        a = sel.accepted[k]
        entry = rivals.get(id(a))
        if entry is None or entry[0] is not a or len(entry[1]) < 2:
            continue
        claimed = sel.context(k, pool, free)
        done = [(chk.score(claimed), T, chk, method) for _, T, chk, method in entry[1]]
        score, T, chk, method = done[_choose_rival(model, scene, done)]
        if score < sel.params.min_score or _same_pose(model, T, a.T, 0.01, 1.0):
            continue   # (a rival below ``min_score`` would drop the instance in the final prune)
        win = _Candidate(T, method, chk, T[:3, :3] @ model.centre + T[:3, 3])
        if any(sel._pair_conflict(win, b) for j, b in enumerate(sel.accepted) if j != k):
            continue
        sel.accepted[k] = win
        rivals[id(win)] = (win, entry[1])
        changed = True
    if changed:
        sel.reclaim()
