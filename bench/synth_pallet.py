"""Synthetic pallet scenes: exact ray casting of floor, EUR pallet and cartons into a ToF-like depth camera."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from cellctl.frame import Intrinsics

PALLET = (1.2, 0.8, 0.144)        # EUR pallet L x W x H (m)
CARTONS = [(0.40, 0.30, 0.25), (0.60, 0.40, 0.30), (0.30, 0.30, 0.20), (0.35, 0.25, 0.18)]
CAMERAS = {"vga": (640, 480, 570.0), "sxga": (1280, 1024, 1100.0)}


@dataclass
class GTBox:
    T: np.ndarray                 # base frame pose (box frame convention of cellctl.vision.boxes)
    size: tuple
    requested: bool               # same size as the requested one
    visible: float = 0.0          # seen fraction of the face looked at (top or front)


@dataclass
class Scene:
    depth: np.ndarray             # H x W metres, 0 invalid
    intr: Intrinsics
    T_base_camera: np.ndarray
    box_size: tuple               # requested size
    boxes: list = field(default_factory=list)
    view: str = "top"
    kind: str = ""


def _box_mesh(size, T):
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(-0.5 * np.asarray(size))
    m.transform(T)
    return m


def _pallet_meshes(T_floor_pallet):
    """EUR pallet: 5 top deck boards along the length, 9 blocks, 3 bottom boards (approximate)."""
    L, W, H = PALLET
    parts = []
    top_t, block_h, bot_t = 0.022, 0.078, 0.022
    widths = [0.145, 0.100, 0.145, 0.100, 0.145]
    ys = np.linspace(-W / 2 + widths[0] / 2, W / 2 - widths[-1] / 2, 5)
    for y, bw in zip(ys, widths):
        parts.append(((L, bw, top_t), (0, y, H - top_t / 2)))
    for x in (-L / 2 + 0.072, 0, L / 2 - 0.072):
        parts.append(((0.145, W, 0.022), (x, 0, bot_t + block_h + 0.011)))
        for y in (-W / 2 + 0.072, 0, W / 2 - 0.072):
            parts.append(((0.145, 0.145, block_h), (x, y, bot_t + block_h / 2)))
        parts.append(((0.145, W, bot_t), (x, 0, bot_t / 2)))
    out = []
    for size, c in parts:
        T = np.eye(4)
        T[:3, 3] = c
        out.append(_box_mesh(size, T_floor_pallet @ T))
    return out


def _layer_grid(a, b, gap, rng, n_max=None):
    """Centres (x, y) of an a x b grid filling the pallet top; list of (x, y)."""
    L, W = PALLET[0], PALLET[1]
    # up to 1 cm overhang on each side of the pallet
    nx = max(1, int((L + 0.02 + gap) // (a + gap)))
    ny = max(1, int((W + 0.02 + gap) // (b + gap)))
    xs = (np.arange(nx) - (nx - 1) / 2) * (a + gap)
    ys = (np.arange(ny) - (ny - 1) / 2) * (b + gap)
    return [(x, y) for x in xs for y in ys]


def make_stack(rng, size, *, layers=2, interlock=True, partial=0.0, gap=None, jitter=True,
               wrong=None, overlapping=False):
    """Box poses on the pallet (base frame = floor, pallet centred at the origin).

    ``wrong``: None, or a list of sizes some top-layer boxes are replaced by. ``overlapping``:
    leave interpenetrating cartons as drawn (the layouts before the ``separate`` fix; only for
    tests pinned to those scenes). Returns a list of (T, size, requested)."""
    L, W, H = size
    out, gaps = [], []
    z = PALLET[2]
    for k in range(layers):
        rot = interlock and (k % 2 == 1)
        a, b = (W, L) if rot else (L, W)
        g = rng.uniform(0.0, 0.008) if gap is None else gap
        cells = _layer_grid(a, b, g, rng)
        last = k == layers - 1
        for (x, y) in cells:
            if last and partial > 0 and rng.random() < partial:
                continue
            yaw = (math.pi / 2 if rot else 0.0)
            sz = size
            req = True
            if jitter:
                yaw += math.radians(rng.uniform(-1.0, 1.0))
                x += rng.uniform(-0.002, 0.002)
                y += rng.uniform(-0.002, 0.002)
            h = H
            if last and wrong:
                sz = tuple(wrong[int(rng.integers(len(wrong)))])
                req = False
                h = sz[2]
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
            T[:3, 3] = [x, y, z + h / 2]
            out.append((T, sz, req))
            gaps.append(g)
        z += H
    if not overlapping:
        separate(out, gaps)
    return out


def _footprint(T, size):
    """Corners (4 x 2) of a z-yawed box's footprint."""
    hx, hy = 0.5 * size[0], 0.5 * size[1]
    loc = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return loc @ T[:2, :2].T + T[:2, 3]


def _penetration(A, B):
    """Penetration depth of two convex polygons (separating axis test) and the unit axis
    (pointing from A towards B) along which moving them apart by that depth separates them."""
    best, axis = math.inf, None
    for P in (A, B):
        E = np.roll(P, -1, 0) - P
        for n in np.stack([E[:, 1], -E[:, 0]], 1):
            n = n / np.linalg.norm(n)
            pa, pb = A @ n, B @ n
            o = min(pa.max(), pb.max()) - max(pa.min(), pb.min())
            if o <= 0:
                return 0.0, None
            if o < best:
                best, axis = o, n
    if (B.mean(0) - A.mean(0)) @ axis < 0:
        axis = -axis
    return best, axis


def separate(boxes, gaps=None, clearance=1e-5, max_iter=500):
    """Move interpenetrating cartons of a layer apart, in place (no random numbers drawn).

    The per-box jitter (1 deg yaw, 2 mm shift) of cartons placed with gaps under a few mm, and
    wrong-size cartons longer than the grid cell (1.25 L), would interpenetrate their neighbours;
    no real pallet can hold that. Each overlapping pair of cartons whose heights overlap is pushed
    apart symmetrically along the separating axis of least penetration until it stands the
    layer's gap apart (``gaps[i]``, the gap drawn for box i's layer; at least ``clearance``), and
    again until no pair overlaps: rows spread outwards. Pairs that do not overlap are not moved,
    so scenes without an overlap are unchanged. ``boxes``: list of (T, size, requested), z up."""
    for _ in range(max_iter):
        moved = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (Ti, si, _), (Tj, sj, _) = boxes[i], boxes[j]
                dz = min(Ti[2, 3] + si[2] / 2, Tj[2, 3] + sj[2] / 2) - max(Ti[2, 3] - si[2] / 2, Tj[2, 3] - sj[2] / 2)
                if dz <= clearance:
                    continue
                d, n = _penetration(_footprint(Ti, si), _footprint(Tj, sj))
                if d <= 0:
                    continue
                sep = max(clearance, gaps[i] if gaps else 0.0, gaps[j] if gaps else 0.0)
                step = 0.5 * (d + sep)
                Ti[:2, 3] -= step * n
                Tj[:2, 3] += step * n
                moved = True
        if not moved:
            return boxes
    raise RuntimeError("cartons could not be separated")


def solid_overlaps(meshes, tol=1e-6):
    """Pairs (i, j, depth m) of ``meshes`` that interpenetrate by more than ``tol``. Every solid of
    a scene (floor slab, pallet boards and blocks, cartons, the stray cylinder) is a prism along z:
    its xy outline (convex hull of the vertices) between its lowest and highest vertex."""
    from scipy.spatial import ConvexHull

    pr = []
    for m in meshes:
        V = np.asarray(m.vertices)
        P = V[:, :2]
        pr.append((P[ConvexHull(P).vertices], V[:, 2].min(), V[:, 2].max()))
    out = []
    for i in range(len(pr)):
        for j in range(i + 1, len(pr)):
            (A, a0, a1), (B, b0, b1) = pr[i], pr[j]
            dz = min(a1, b1) - max(a0, b0)
            if dz <= tol:
                continue
            d = min(dz, _penetration(A, B)[0])
            if d > tol:
                out.append((i, j, float(d)))
    return out


def look_at(eye, target, up=(0, 0, 1)):
    """T_base_camera for an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    zc = target - eye
    zc /= np.linalg.norm(zc)
    upv = np.asarray(up, float)
    if abs(zc @ upv) > 0.99:
        upv = np.array([0.0, 1.0, 0.0])
    xc = np.cross(zc, -upv)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = xc, yc, zc, eye
    return T


def render(meshes, T_base_camera, intr: Intrinsics, window=None):
    """Exact ray casting -> depth (m along z), geometry id, triangle id and normal per pixel.
    ``window`` = (u0, v0, u1, v1) renders only that pixel rectangle."""
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    u0, v0, u1, v1 = window or (0, 0, intr.width, intr.height)
    u, v = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
    hh, ww = u.shape
    dirs_c = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    dirs = dirs_c.reshape(-1, 3) @ R.T
    rays = np.concatenate([np.broadcast_to(t, dirs.shape), dirs], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    th = ans["t_hit"].numpy().reshape(hh, ww)
    gid = ans["geometry_ids"].numpy().reshape(hh, ww).astype(np.int64)
    pid = ans["primitive_ids"].numpy().reshape(hh, ww).astype(np.int64)
    normals = ans["primitive_normals"].numpy().reshape(hh, ww, 3)
    depth = np.where(np.isfinite(th), th, 0).astype(np.float32)
    miss = ~np.isfinite(th)
    gid[miss] = -1
    return depth, gid, pid, normals


def tof_noise(depth, rng, *, dropout=0.01, flying=0.5):
    """ToF-like noise: sigma 1 mm + 1.5 mm/m, random and clustered dropouts, flying pixels at steps."""
    z = depth.copy()
    ok = z > 0
    z[ok] += rng.normal(0, 1, ok.sum()) * (0.001 + 0.0015 * z[ok])
    # flying pixels: at depth discontinuities mix the two sides
    zp = np.pad(depth, 1, mode="edge")
    jump = np.zeros_like(ok)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        nb = zp[1 + dy:1 + dy + depth.shape[0], 1 + dx:1 + dx + depth.shape[1]]
        jump |= (np.abs(nb - depth) > 0.03) & (nb > 0) & (depth > 0) & (nb > depth)
        sel = jump & (rng.random(depth.shape) < flying * 0.25)
        a = rng.random(sel.sum())
        z[sel] = a * depth[sel] + (1 - a) * nb[sel]
    # dropouts: isolated pixels and small blobs
    drop = rng.random(z.shape) < dropout
    nblob = int(dropout * z.size / 400)
    for _ in range(nblob):
        cy, cx = rng.integers(0, z.shape[0]), rng.integers(0, z.shape[1])
        r = int(rng.integers(2, 7))
        drop[max(0, cy - r):cy + r, max(0, cx - r):cx + r] = True
    z[drop] = 0
    return z.astype(np.float32)


def make_scene(rng, *, kind="stack", view="top", camera="vga", size=None, noise=True, overlapping=False):
    """One random scene. kind: stack | interlock | partial | empty | wrong | touching | stray.
    ``overlapping=True`` gives the scene as generated before cartons were kept apart (see
    ``separate``): physically impossible, kept only for tests pinned to those scenes."""
    size = tuple(size or CARTONS[int(rng.integers(len(CARTONS)))])
    w, h, f = CAMERAS[camera]
    intr = Intrinsics(w, h, f, f, (w - 1) / 2 + rng.uniform(-5, 5), (h - 1) / 2 + rng.uniform(-5, 5))
    layers = int(rng.integers(1, 4))
    args = dict(layers=layers, interlock=kind in ("interlock", "partial", "stray"),
                partial=0.4 if kind == "partial" else 0.0, gap=0.0 if kind == "touching" else None,
                overlapping=overlapping)
    if kind == "wrong":
        L, W, H = size
        args["wrong"] = [(L * 1.25, W, H), (L, W * 0.8, H), (L * 0.8, W * 0.8, H)]
    stack = [] if kind == "empty" else make_stack(rng, size, **args)
    # pallet pose on the floor
    T_fp = np.eye(4)
    T_fp[:3, :3] = Rotation.from_euler("z", rng.uniform(-0.15, 0.15)).as_matrix()
    T_fp[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0]
    meshes = [_box_mesh((8.0, 8.0, 0.02), np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.01], [0, 0, 0, 1.0]]))]
    meshes += _pallet_meshes(T_fp)
    n_static = len(meshes)
    boxes = []
    for T, sz, req in stack:
        Tb = T_fp @ T
        boxes.append(GTBox(Tb, tuple(sz), req))
        meshes.append(_box_mesh(sz, Tb))
    top_z = PALLET[2] + layers * size[2] if stack else PALLET[2]
    if kind == "stray" and boxes:
        b = boxes[int(rng.integers(len(boxes)))]
        if b.T[2, 3] + b.size[2] / 2 > top_z - 0.01:
            cyl = o3d.geometry.TriangleMesh.create_cylinder(0.04, 0.12)
            Tc = b.T.copy()
            Tc[:3, 3] += [0.03, -0.02, b.size[2] / 2 + 0.06]
            meshes.append(cyl.transform(Tc))
    if view == "top":
        dist = rng.uniform(1.4, 2.4) if camera == "vga" else rng.uniform(1.6, 2.6)
        eye = T_fp[:3, 3] + [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), top_z + dist]
        target = T_fp[:3, 3] + [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0]
        T_bc = look_at(eye, target, up=(math.cos(rng.uniform(0, 6.3)), math.sin(rng.uniform(0, 6.3)), 0))
    else:
        # mobile manipulator: camera in front of the pallet's long side, roughly horizontal
        dist = rng.uniform(1.7, 2.4)
        yaw = math.radians(rng.uniform(-10, 10))
        d = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        eye = T_fp[:3, 3] + d * dist + [0, 0, rng.uniform(0.6, 1.0)]
        target = T_fp[:3, 3] + [0, 0, max(0.3, top_z * 0.55)]
        T_bc = look_at(eye, target)
    depth, gid, pid, nrm = render(meshes, T_bc, intr)
    # visibility of each box's looked-at face: pixels on that face vs. the same face unoccluded
    for i, b in enumerate(boxes):
        gi = n_static + i
        if view == "top":
            want = b.T[:3, 2]
        else:
            # the side face most facing the camera
            cands = [b.T[:3, 0], -b.T[:3, 0], b.T[:3, 1], -b.T[:3, 1]]
            to_cam = T_bc[:3, 3] - b.T[:3, 3]
            want = max(cands, key=lambda v: v @ to_cam)
        on_face = (gid.ravel() == gi) & (nrm.reshape(-1, 3) @ want > 0.99)
        seen = on_face.sum()
        corners = np.array([[sx, sy, sz] for sx in (-.5, .5) for sy in (-.5, .5) for sz in (-.5, .5)]) * b.size
        Pc = (corners @ b.T[:3, :3].T + b.T[:3, 3] - T_bc[:3, 3]) @ T_bc[:3, :3]
        if np.any(Pc[:, 2] <= 0.01):
            b.visible = 0.0
            continue
        uu = intr.fx * Pc[:, 0] / Pc[:, 2] + intr.cx
        vv = intr.fy * Pc[:, 1] / Pc[:, 2] + intr.cy
        win = (int(np.clip(np.floor(uu.min()), 0, intr.width)), int(np.clip(np.floor(vv.min()), 0, intr.height)),
               int(np.clip(np.ceil(uu.max()) + 1, 0, intr.width)), int(np.clip(np.ceil(vv.max()) + 1, 0, intr.height)))
        if win[2] <= win[0] or win[3] <= win[1]:
            b.visible = 0.0
            continue
        _, sgid, _, snrm = render([_box_mesh(b.size, b.T)], T_bc, intr, window=win)
        full = ((sgid.ravel() == 0) & (snrm.reshape(-1, 3) @ want > 0.99)).sum()
        b.visible = float(seen / full) if full > 0 else 0.0
    if noise:
        depth = tof_noise(depth, rng)
    return Scene(depth, intr, T_bc, size, boxes, view, kind)
