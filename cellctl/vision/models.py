"""Model library: CAD mesh -> template cloud (+ FPFH cached on disk by mesh hash), CAD-like test parts
(L-bracket, flange with holes, pin shaft with head) and single-view synthetic scans of meshes.

Public API (stable):

- ``Template`` — points / normals (N x 3, metres, model frame), diameter, source hash.
- ``mesh_sha256(path) -> str``
- ``template_from_mesh(mesh, *, spacing=None, distinctive=None, seed=0) -> Template``
- ``ModelLibrary(cache_dir=None)`` with ``.template(path, units="auto", spacing=None)`` and
  ``.features(template, voxel, feature_radius=None, normal_radius=None)`` (both cached on disk).
- ``default_cache_dir()`` — $CELLCTL_CACHE_DIR, else ~/.cache/cellctl/models.
- ``l_bracket(...)``, ``flange(...)``, ``pin_shaft(...)`` -> open3d TriangleMesh (metres).
- ``render_scan(meshes_with_poses, T_camera_world, intrinsics, *, noise_sigma, outlier_fraction, seed)``
  -> N x 3 points (camera frame), a ray-cast depth-camera view.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellctl.vision.io import _o3d, read_model_info

log = logging.getLogger(__name__)

CACHE_VERSION = 1


@dataclass
class Template:
    """A model as a point template: ``points``/``normals`` N x 3 (metres, model frame, normals
    outward for a closed consistently wound mesh), ``diameter`` (metres, bounding-box diagonal),
    ``spacing`` (sampling step, metres), ``key`` (hash of the source mesh + sampling settings)."""

    points: np.ndarray
    normals: np.ndarray
    diameter: float
    spacing: float
    key: str = ""
    name: str = ""
    is_complete: bool = True
    unit: str = "m"
    unit_reason: str = ""

    def to_o3d(self):
        from cellctl.vision.io import to_o3d

        return to_o3d(self.points, self.normals)


def default_cache_dir() -> Path:
    """$CELLCTL_CACHE_DIR if set, else ~/.cache/cellctl/models."""
    env = os.environ.get("CELLCTL_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "cellctl" / "models"


def mesh_sha256(path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sample_mesh(mesh, spacing: float, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random surface samples about ``spacing`` apart (metres), thinned on a voxel
    grid of that size; returns (points, triangle normals). Seeded: identical for identical input."""
    from cellctl.vision.features import uniform_keypoints

    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.triangles, dtype=np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    keep = area > 0
    a, b, c, cr, area = a[keep], b[keep], c[keep], cr[keep], area[keep]
    n_tri = cr / (2.0 * area[:, None])
    total = float(area.sum())
    n = int(min(2_000_000, max(1000, 4.0 * total / spacing ** 2)))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(area), size=n, p=area / total)
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    pts = a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])
    nrm = n_tri[tri]
    idx = uniform_keypoints(pts, spacing)
    return pts[idx], nrm[idx]


def _surface_variation(pts: np.ndarray, radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    out = np.zeros(len(pts))
    for i, nb in enumerate(tree.query_ball_point(pts, radius)):
        if len(nb) < 5:
            continue
        ev = np.linalg.eigvalsh(np.cov(pts[nb].T))
        out[i] = ev[0] / max(ev.sum(), 1e-18)
    return out


def template_from_mesh(mesh, *, spacing: float | None = None, distinctive: float | None = None,
                       seed: int = 0, name: str = "", key: str = "") -> Template:
    """Sample a mesh (metres) into a template cloud with outward normals.

    ``spacing`` default: diameter / 150. ``distinctive`` (0..1): keep only that fraction of the
    samples, the ones with the highest surface variation (edges, holes, fillets — the pin seed's
    "key surfaces"), plus every 4th of the others so flat faces still constrain ICP."""
    mesh = _o3d().geometry.TriangleMesh(mesh)
    V = np.asarray(mesh.vertices)
    D = float(np.linalg.norm(V.max(0) - V.min(0)))
    sp = spacing or D / 150.0
    pts, nrm = sample_mesh(mesh, sp, seed=seed)
    # outward normals: flip the whole set when most point towards the centroid (inverted winding)
    if np.mean(np.sum((pts - pts.mean(0)) * nrm, axis=1) < 0) > 0.5:
        nrm = -nrm
    if distinctive is not None and 0 < distinctive < 1:
        sv = _surface_variation(pts, 4 * sp)
        thr = np.quantile(sv, 1 - distinctive)
        strong = sv >= thr
        rest = np.flatnonzero(~strong)[::4]
        sel = np.sort(np.r_[np.flatnonzero(strong), rest])
        pts, nrm = pts[sel], nrm[sel]
    return Template(points=pts, normals=nrm, diameter=D, spacing=sp, key=key, name=name)


# a model cloud of which no camera direction sees more than this share is sampled all round
COMPLETE_VIEW_FRACTION = 0.75


def _cloud_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of a cloud (metres; on at most 5000 of its points)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=float)
    sub = P[:: max(1, len(P) // 5000)]
    d, _ = cKDTree(P).query(sub, k=2)
    return float(np.median(d[:, 1]))


def complete_cloud_normals(points, normals=None, *, views: int = 26) -> np.ndarray | None:
    """Outward unit normals (N x 3) of a model cloud sampled all round the part, or None for a
    one-view scan (some direction sees more than ``COMPLETE_VIEW_FRACTION`` of it).

    Visibility from each of ``views`` directions (Fibonacci lattice; first the origin's side) comes from an orthographic
    depth buffer (pixel 2 point spacings): a point is seen when it lies within 3 spacings of the
    nearest depth in its pixel. Given ``normals`` are kept (the whole set flipped when most
    disagree with the visibility); otherwise they are estimated from neighbours within 3
    spacings and each one's sign is set to the side from which the point is seen (points seen
    from no direction point away from the centroid)."""
    import open3d as o3d

    P = np.asarray(points, dtype=float)
    if len(P) < 50:
        return None
    c = P.mean(0)
    k = np.arange(views) + 0.5
    phi, th = np.arccos(1 - 2 * k / views), np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    if np.linalg.norm(c) > 1e-9:
        # a scan in its camera frame is seen whole from the origin's side: that direction first
        dirs = np.vstack([-c / np.linalg.norm(c), dirs])
    sp = _cloud_spacing(P)
    pix, tol = 2.0 * sp, 3.0 * sp
    Q = P - c
    seen = np.zeros_like(P)
    for d in dirs:
        a = np.cross(d, (1.0, 0.0, 0.0) if abs(d[0]) < 0.9 else (0.0, 1.0, 0.0))
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        uv = np.floor(np.c_[Q @ a, Q @ b] / pix).astype(np.int64)
        uv -= uv.min(0)
        cell = uv[:, 0] * (int(uv[:, 1].max()) + 1) + uv[:, 1]
        depth = -(Q @ d)
        nearest = np.full(int(cell.max()) + 1, np.inf)
        np.minimum.at(nearest, cell, depth)
        vis = depth <= nearest[cell] + tol
        if vis.mean() > COMPLETE_VIEW_FRACTION:
            return None
        seen[vis] += d
    if normals is not None and len(normals) == len(P):
        N = np.asarray(normals, dtype=float)
        N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
        agree = np.sum(N * seen, axis=1) >= 0
        return N if agree.mean() >= 0.5 else -N
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * sp, max_nn=30))
    N = np.asarray(pcd.normals).copy()
    unseen = np.linalg.norm(seen, axis=1) < 1e-9
    seen[unseen] = Q[unseen]
    N[np.sum(N * seen, axis=1) < 0] *= -1
    return N


class ModelLibrary:
    """Templates and their FPFH features, cached on disk under ``cache_dir`` keyed by the SHA-256
    of the model file and the sampling / feature settings (a changed file gets a new entry)."""

    def __init__(self, cache_dir=None):
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
        self._mem: dict = {}

    def _path(self, key: str) -> Path:
        return self.cache_dir / f"{key}.npz"

    def _load(self, key: str):
        p = self._path(key)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError):
            log.warning("model cache entry %s unreadable; recomputing", p)
            return None

    def _store(self, key: str, **arrays) -> None:
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = self._path(key).with_suffix(".tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, self._path(key))
        except OSError as e:
            log.warning("cannot write model cache %s: %s", self.cache_dir, e)

    def template(self, path, units: str = "auto", spacing: float | None = None,
                 distinctive: float | None = None) -> Template:
        """Template of a model file: a mesh is sampled (template_from_mesh), a cloud is used as is
        (normals estimated later). Raises io.CloudIOError for bad files."""
        from cellctl.vision.preprocess import diameter

        cloud, mesh, info = read_model_info(path, units)
        h = mesh_sha256(path)
        key = hashlib.sha256(f"v{CACHE_VERSION}|{h}|{info['scale']}|{spacing}|{distinctive}".encode()).hexdigest()[:32]
        if key in self._mem:
            return self._mem[key]
        if cloud is not None:
            # a cloud sampled all round the part (a CAD export) is used like a mesh template,
            # with outward normals; a one-view scan keeps its own handling
            done = complete_cloud_normals(cloud.points, cloud.normals)
            if done is not None:
                t = Template(points=cloud.points, normals=done, diameter=diameter(cloud.points),
                             spacing=_cloud_spacing(cloud.points), key=key, name=Path(path).name)
            else:
                t = Template(points=cloud.points,
                             normals=cloud.normals if cloud.normals is not None else np.zeros((0, 3)),
                             diameter=diameter(cloud.points), spacing=0.0, key=key, name=Path(path).name,
                             is_complete=False)
        else:
            z = self._load(key)
            if z is not None:
                t = Template(points=z["points"], normals=z["normals"], diameter=float(z["diameter"]),
                             spacing=float(z["spacing"]), key=key, name=Path(path).name)
            else:
                t = template_from_mesh(mesh, spacing=spacing, distinctive=distinctive, name=Path(path).name, key=key)
                self._store(key, points=t.points, normals=t.normals, diameter=np.float64(t.diameter),
                            spacing=np.float64(t.spacing))
        t.unit = info["unit"]
        t.unit_reason = info["unit_reason"]
        self._mem[key] = t
        return t

    def features(self, template: Template, voxel: float, *, feature_radius: float | None = None,
                 normal_radius: float | None = None):
        """register.Features of a template at ``voxel`` (metres), cached on disk for mesh templates."""
        from cellctl.vision.io import to_o3d
        from cellctl.vision.register import prepare_features

        fr = feature_radius or 5.0 * voxel
        nr = normal_radius or 2.0 * voxel
        key = hashlib.sha256(f"{template.key}|f|{voxel:.9g}|{fr:.9g}|{nr:.9g}".encode()).hexdigest()[:32]

        def compute():
            has_n = len(template.normals) == len(template.points)
            src = to_o3d(template.points, template.normals if has_n else None)
            return prepare_features(src, voxel, normal_radius=nr, feature_radius=fr,
                                    orient="keep" if has_n and template.is_complete else "auto")
        return self._cached_features(key, template, voxel, compute)

    def _cached_features(self, key: str, template: Template, voxel: float, compute):
        """Features under ``key``: from memory, else from the disk cache (complete templates with
        a key only), else ``compute()`` and store them."""
        from cellctl.vision.io import to_o3d
        from cellctl.vision.register import Features

        if key in self._mem:
            return self._mem[key]
        cacheable = template.is_complete and template.key
        z = self._load(key) if cacheable else None
        if z is not None:
            f = Features(pcd=to_o3d(z["points"], z["normals"]), fpfh=z["fpfh"], voxel=voxel)
        else:
            f = compute()
            if cacheable:
                self._store(key, points=np.asarray(f.pcd.points), normals=np.asarray(f.pcd.normals), fpfh=f.fpfh)
        self._mem[key] = f
        return f

    def view_features(self, template: Template, voxel: float, n_views: int = 16, *,
                      feature_radius: float | None = None):
        """register.multiview_features of a complete template at ``voxel`` (metres) from
        ``n_views`` directions (FPFH per simulated camera view), cached on disk like ``features``."""
        from cellctl.vision.register import multiview_features

        fr = feature_radius or 5.0 * voxel
        key = hashlib.sha256(f"{template.key}|mv|{voxel:.9g}|{fr:.9g}|{int(n_views)}".encode()).hexdigest()[:32]
        return self._cached_features(key, template, voxel, lambda: multiview_features(
            template.points, template.normals, voxel, n_views=n_views, feature_radius=fr))

# ---------------------------------------------------------------- CAD-like parts (metres)
def _merge(meshes):
    o3d = _o3d()
    out = o3d.geometry.TriangleMesh()
    for m in meshes:
        out += m
    out.compute_triangle_normals()
    return out


def _box(sx, sy, sz, at):
    o3d = _o3d()
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate(np.asarray(at, dtype=float))
    return m


def l_bracket(length: float = 0.12, width: float = 0.06, height: float = 0.08, thickness: float = 0.008):
    """An L-shaped bracket: a base plate (length x width) and an upright flange (height), both of
    ``thickness``; an extra gusset makes it chiral so a pose is unique. Origin at a base corner."""
    t = thickness
    base = _box(length, width, t, (0, 0, 0))
    wall = _box(t, width, height, (0, 0, 0))
    gusset = _box(length * 0.4, t, height * 0.45, (0, 0.2 * width, 0))
    return _merge([base, wall, gusset])


def flange(outer_radius: float = 0.06, inner_radius: float = 0.02, thickness: float = 0.012,
           holes: int = 4, hole_radius: float = 0.007, hub_radius: float = 0.03, hub_height: float = 0.025,
           resolution: int = 96):
    """A round flange with a central bore, a hub and ``holes`` bolt holes on a pitch circle, plus
    a locating notch so the pose is unique. Axis z, origin at the bottom face centre."""
    from scipy.spatial import Delaunay

    o3d = _o3d()
    # annulus with holes, triangulated in 2D then extruded
    ang = np.linspace(0, 2 * np.pi, resolution, endpoint=False)
    rings = [np.c_[outer_radius * np.cos(ang), outer_radius * np.sin(ang)],
             np.c_[inner_radius * np.cos(ang), inner_radius * np.sin(ang)]]
    pitch = 0.5 * (outer_radius + max(inner_radius, hub_radius))
    ha = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    centres = [(pitch * np.cos(2 * np.pi * k / holes), pitch * np.sin(2 * np.pi * k / holes)) for k in range(holes)]
    for cx, cy in centres:
        rings.append(np.c_[cx + hole_radius * np.cos(ha), cy + hole_radius * np.sin(ha)])
    # interior fill points
    g = np.linspace(-outer_radius, outer_radius, 40)
    gx, gy = np.meshgrid(g, g)
    fill = np.c_[gx.ravel(), gy.ravel()]
    pts2 = np.vstack(rings + [fill])
    r = np.linalg.norm(pts2, axis=1)
    inside = (r <= outer_radius + 1e-9) & (r >= inner_radius - 1e-9)
    for cx, cy in centres:
        inside &= np.hypot(pts2[:, 0] - cx, pts2[:, 1] - cy) >= hole_radius - 1e-9
    pts2 = pts2[inside]
    tri = Delaunay(pts2).simplices
    cen = pts2[tri].mean(1)
    rc = np.linalg.norm(cen, axis=1)
    ok = (rc < outer_radius) & (rc > inner_radius)
    for cx, cy in centres:
        ok &= np.hypot(cen[:, 0] - cx, cen[:, 1] - cy) > hole_radius
    tri = tri[ok]
    # counter-clockwise in the plane, so the top face normals point to +z
    a2, b2, c2 = pts2[tri[:, 0]], pts2[tri[:, 1]], pts2[tri[:, 2]]
    cw = ((b2[:, 0] - a2[:, 0]) * (c2[:, 1] - a2[:, 1]) - (b2[:, 1] - a2[:, 1]) * (c2[:, 0] - a2[:, 0])) < 0
    tri[cw] = tri[cw][:, ::-1]
    n = len(pts2)
    V = np.vstack([np.c_[pts2, np.zeros(n)], np.c_[pts2, np.full(n, thickness)]])
    F = [tri[:, ::-1], tri + n]
    # side walls along every boundary edge (edges used by one triangle)
    e = np.sort(np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    for a, b in uniq[cnt == 1]:
        F.append(np.array([[a, b, b + n], [a, b + n, a + n]]))
    plate = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(np.vstack(F)))
    plate.orient_triangles()
    plate.compute_triangle_normals()
    if np.mean(np.asarray(plate.triangle_normals)[len(tri):2 * len(tri), 2]) < 0:
        plate.triangles = o3d.utility.Vector3iVector(np.asarray(plate.triangles)[:, ::-1])

    hub = o3d.geometry.TriangleMesh.create_cylinder(hub_radius, hub_height, resolution=48, split=1)
    hub.translate((0, 0, thickness + hub_height / 2))
    notch = _box(0.012, 0.008, 0.006, (outer_radius - 0.014, -0.004, thickness))
    return _merge([plate, hub, notch])


def gear(root_radius: float = 0.04, tooth_height: float = 0.01, tooth_width: float = 0.012,
         thickness: float = 0.02, teeth: int = 12, missing: int = 4, hub_radius: float = 0.018,
         hub_height: float = 0.012):
    """A spur-gear-like part: a disc with ``teeth`` box teeth of which tooth ``missing`` is left
    out, a hub on top and a key on the hub, so the pose is unique although a turn by one tooth
    pitch fits almost as well. Axis z, origin at the bottom face centre (metres)."""
    o3d = _o3d()
    disc = o3d.geometry.TriangleMesh.create_cylinder(root_radius, thickness, resolution=72, split=1)
    disc.translate((0, 0, thickness / 2))
    parts = [disc]
    for k in range(teeth):
        if k == missing:
            continue
        a = 2 * np.pi * k / teeth
        t = _box(tooth_height + 0.002, tooth_width, thickness, (root_radius - 0.002, -tooth_width / 2, 0.0))
        t.rotate(o3d.geometry.get_rotation_matrix_from_axis_angle((0, 0, a)), center=(0, 0, 0))
        parts.append(t)
    hub = o3d.geometry.TriangleMesh.create_cylinder(hub_radius, hub_height, resolution=48, split=1)
    hub.translate((0, 0, thickness + hub_height / 2))
    key = _box(0.006, 0.004, 0.006, (hub_radius - 0.002, -0.002, thickness + hub_height))
    return _merge(parts + [hub, key])


def pin_shaft(shaft_radius: float = 0.02, shaft_length: float = 0.16, head_radius: float = 0.032,
              head_height: float = 0.02, flat_depth: float = 0.006):
    """A derrick pin shaft: a cylinder with a larger head. Model frame (the pin seed's convention):
    origin at the centre of the head's top face, z along the axis pointing out of the top face,
    the shaft below (z < 0). A small lug on one side of the head (``flat_depth`` deep) marks the
    rotation about z; at coarse resolution the part is a body of revolution."""
    o3d = _o3d()
    head = o3d.geometry.TriangleMesh.create_cylinder(head_radius, head_height, resolution=64, split=1)
    head.translate((0, 0, -head_height / 2))
    shaft = o3d.geometry.TriangleMesh.create_cylinder(shaft_radius, shaft_length, resolution=64, split=1)
    shaft.translate((0, 0, -head_height - shaft_length / 2))
    parts = [head, shaft]
    if flat_depth > 0:
        parts.append(_box(flat_depth * 2, head_radius * 0.8, head_height * 0.8,
                          (head_radius - flat_depth * 0.5, -head_radius * 0.4, -head_height * 0.9)))
    return _merge(parts)


# ---------------------------------------------------------------- synthetic single-view scans
def render_scan(meshes_with_poses, T_camera_world, intrinsics, *, noise_sigma: float = 0.0,
                outlier_fraction: float = 0.0, seed: int = 0, max_range: float = 10.0):
    """Ray-cast a depth camera view of meshes (metres). ``meshes_with_poses`` = [(mesh, T_world_mesh)];
    ``T_camera_world`` 4x4; ``intrinsics`` with width/height/fx/fy/cx/cy. Gaussian noise of
    ``noise_sigma`` (metres) along each ray and ``outlier_fraction`` of points scattered in the
    view frustum. Returns (points N x 3 in the camera frame, mesh id per point, -1 for outliers)."""
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    T_cw = np.asarray(T_camera_world, dtype=float)
    ids = []
    for mesh, T_wm in meshes_with_poses:
        m = o3d.geometry.TriangleMesh(mesh)
        m.transform(T_cw @ np.asarray(T_wm, dtype=float))
        ids.append(scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m)))
    w, h = int(intrinsics.width), int(intrinsics.height)
    v, u = np.indices((h, w), dtype=np.float32)
    d = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t) & (t < max_range)
    dirs = rays[ok, 3:].astype(np.float64)
    rng = np.random.default_rng(seed)
    z = t[ok].astype(np.float64) + (rng.normal(0, noise_sigma, ok.sum()) if noise_sigma > 0 else 0.0)
    pts = dirs * z[:, None]
    lab = np.array([ids.index(g) if g in ids else -1 for g in range(max(ids) + 1)])[gid[ok]] if ids else gid[ok]
    n_out = int(round(outlier_fraction * len(pts)))
    if n_out > 0:
        pick = rng.choice(len(pts), n_out, replace=False)
        out = pts[pick] * rng.uniform(0.7, 1.3, (n_out, 1)) + rng.normal(0, 0.02, (n_out, 3))
        pts = np.vstack([pts, out])
        lab = np.r_[lab, np.full(n_out, -1)]
    return pts, lab


@dataclass
class SyntheticScene:
    """A synthetic single-view scan: ``points`` N x 3 (camera frame, metres), ``T_camera_model``
    (ground truth), ``visible_fraction`` (of the model's surface samples seen by the camera)."""

    points: np.ndarray
    T_camera_model: np.ndarray
    visible_fraction: float
    labels: np.ndarray


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera for an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, y, z]
    T[:3, 3] = eye
    return T


def synthetic_scene(mesh, *, seed: int = 0, noise_sigma: float = 0.001, outlier_fraction: float = 0.01,
                    visible_range=(0.3, 0.7), clutter: int = 3, table: bool = True, intrinsics=None,
                    template: Template | None = None, max_tries: int = 30) -> SyntheticScene:
    """Place ``mesh`` (metres) in a random resting pose on a table with ``clutter`` random boxes /
    cylinders / spheres around it, view it from a random camera on the upper hemisphere, ray-cast
    with noise and outliers. Retries views until the visible fraction lies in ``visible_range``."""
    from scipy.spatial.transform import Rotation

    from cellctl.frame import Intrinsics

    o3d = _o3d()
    intr = intrinsics or Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)
    rng = np.random.default_rng(seed)
    tp = template or template_from_mesh(mesh, seed=seed)
    D = tp.diameter
    vis = 0.0
    for attempt in range(max_tries):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        T_wm = np.eye(4)
        T_wm[:3, :3] = R
        p = tp.points @ R.T
        T_wm[:3, 3] = [-p[:, 0].mean(), -p[:, 1].mean(), -p[:, 2].min()]
        items = [(mesh, T_wm)]
        if table:
            items.append((_box(8 * D + 1.0, 8 * D + 1.0, 0.02, (-(4 * D + 0.5), -(4 * D + 0.5), -0.02)), np.eye(4)))
        for k in range(clutter):
            s = D * rng.uniform(0.3, 0.8)
            kind = k % 3
            if kind == 0:
                c = o3d.geometry.TriangleMesh.create_box(s, s * rng.uniform(0.5, 1), s * rng.uniform(0.4, 1))
                c.translate((-s / 2, -s / 4, 0))
            elif kind == 1:
                c = o3d.geometry.TriangleMesh.create_cylinder(s / 3, s, resolution=32)
                c.translate((0, 0, s / 2))
            else:
                c = o3d.geometry.TriangleMesh.create_sphere(s / 3, resolution=20)
                c.translate((0, 0, s / 3))
            a = rng.uniform(0, 2 * np.pi)
            r = D * rng.uniform(0.75, 1.4)
            Tc = np.eye(4)
            Tc[:3, :3] = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix()
            Tc[:3, 3] = [r * np.cos(a), r * np.sin(a), 0]
            items.append((c, Tc))
        elev = rng.uniform(np.radians(25), np.radians(80))
        az = rng.uniform(0, 2 * np.pi)
        dist = max(0.4, 3.0 * D) * rng.uniform(0.9, 1.3)
        centre = np.array([0, 0, float((tp.points @ R.T)[:, 2].max() - (tp.points @ R.T)[:, 2].min()) / 2])
        eye = centre + dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        T_wc = _look_at(eye, centre + rng.normal(0, 0.1 * D, 3))
        T_cw = np.linalg.inv(T_wc)
        T_cm = T_cw @ T_wm
        # visible fraction: template points whose depth matches the noise-free ray cast
        clean, lab = render_scan(items, T_cw, intr, seed=seed)
        pc = tp.points @ T_cm[:3, :3].T + T_cm[:3, 3]
        u = np.round(pc[:, 0] / pc[:, 2] * intr.fx + intr.cx).astype(int)
        v = np.round(pc[:, 1] / pc[:, 2] * intr.fy + intr.cy).astype(int)
        inside = (pc[:, 2] > 0) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        depth = np.full((intr.height, intr.width), np.inf)
        cu = np.round(clean[:, 0] / clean[:, 2] * intr.fx + intr.cx).astype(int)
        cv = np.round(clean[:, 1] / clean[:, 2] * intr.fy + intr.cy).astype(int)
        okc = (cu >= 0) & (cu < intr.width) & (cv >= 0) & (cv < intr.height)
        depth[cv[okc], cu[okc]] = clean[okc, 2]
        seen = np.zeros(len(pc), dtype=bool)
        seen[inside] = np.abs(depth[v[inside], u[inside]] - pc[inside, 2]) < max(2 * tp.spacing, 0.002)
        vis = float(seen.mean())
        if visible_range[0] <= vis <= visible_range[1] and (lab == 0).sum() > 200:
            pts, lab = render_scan(items, T_cw, intr, noise_sigma=noise_sigma,
                                   outlier_fraction=outlier_fraction, seed=seed + 7919 * (attempt + 1))
            return SyntheticScene(points=pts, T_camera_model=T_cm, visible_fraction=vis, labels=lab)
    raise ValueError(f"no view with visible fraction in {visible_range} after {max_tries} tries (last {vis:.2f})")
