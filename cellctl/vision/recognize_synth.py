"""Synthetic bin-picking scenes for recognition tests and benchmarks: several instances of a mesh
piled in a bin, rendered by ray casting from a pinhole camera (occlusion, depth noise), with the
ground-truth pose and visible fraction of every instance. Metres; camera frame as OpenCV.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class SynthScene:
    """``points`` N x 3 in the camera frame; ``grid_index`` their row-major pixel index;
    ``poses`` T_camera_model per instance; ``visible`` fraction of each instance's unoccluded
    pixel count that is seen in the pile; ``shape`` (H, W)."""

    points: np.ndarray
    grid_index: np.ndarray
    shape: tuple[int, int]
    poses: list[np.ndarray]
    visible: np.ndarray


def cad_part():
    """A CAD-like asymmetric part (metres): a 80 x 50 x 12 mm plate with a 20 mm boss and a rib."""
    import open3d as o3d

    plate = o3d.geometry.TriangleMesh.create_box(0.08, 0.05, 0.012)
    boss = o3d.geometry.TriangleMesh.create_cylinder(radius=0.011, height=0.03, resolution=32)
    boss.translate([0.02, 0.025, 0.012 + 0.015])
    rib = o3d.geometry.TriangleMesh.create_box(0.04, 0.008, 0.02)
    rib.translate([0.035, 0.036, 0.012])
    m = plate + boss + rib
    m.translate(-m.get_center())
    m.compute_triangle_normals()
    return m


def _look_down(height: float) -> np.ndarray:
    """T_world_camera: camera ``height`` metres above the world origin looking down (-z)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, height]
    return T


def render(meshes_world: list, floor_size: float, *, K: np.ndarray, shape=(480, 640), height: float = 0.8,
           noise: float = 0.0, rng=None, walls: float = 0.0):
    """Ray-cast meshes (world frame, z up) plus a floor (and bin walls ``walls`` metres high) from a
    camera looking down. Returns (points_camera, grid_index, hit_ids, T_world_camera)."""
    import open3d as o3d

    rng = rng or np.random.default_rng(0)
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m)) for m in meshes_world]
    floor = o3d.geometry.TriangleMesh.create_box(floor_size, floor_size, 0.01)
    floor.translate([-floor_size / 2, -floor_size / 2, -0.01])
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(floor))
    if walls > 0:
        t = 0.03   # wall thickness, metres
        for sx, sy, tx, ty in ((floor_size, t, -floor_size / 2, -floor_size / 2 - t),
                               (floor_size, t, -floor_size / 2, floor_size / 2),
                               (t, floor_size, -floor_size / 2 - t, -floor_size / 2),
                               (t, floor_size, floor_size / 2, -floor_size / 2)):
            w = o3d.geometry.TriangleMesh.create_box(sx, sy, walls)
            w.translate([tx, ty, 0.0])
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(w))
    T_wc = _look_down(height)
    H, W = shape
    v, u = np.indices((H, W), dtype=np.float64)
    d = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    dw = d @ T_wc[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_wc[:3, 3], dw.shape), dw], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t)
    z = t[ok] + (rng.normal(0.0, noise, ok.sum()) if noise > 0 else 0.0)
    pts = d[ok] * z[:, None]
    hit = np.where(np.isin(gid[ok], ids), gid[ok], -1)
    return pts, np.flatnonzero(ok), hit, T_wc


def random_bin(mesh, n: int, *, seed: int = 0, noise: float = 0.0005, fx: float = 572.4, shape=(480, 640),
               height: float | None = None, spread: float = 1.0, walls: bool = True) -> SynthScene:
    """``n`` instances of ``mesh`` (metres) at random orientations piled in a bin below a camera.

    Instances are dropped on a jittered grid with random heights so they overlap and occlude each
    other; ``spread`` scales the grid spacing (smaller: more clutter). Depth noise ``noise`` metres."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    ext = np.asarray(mesh.get_axis_aligned_bounding_box().get_extent())
    diam = float(np.linalg.norm(ext))
    cols = int(np.ceil(np.sqrt(n)))
    pitch = 0.75 * diam * spread
    size = cols * pitch + diam
    height = height or max(0.5, 1.3 * size * fx / shape[1] * 1.0)
    K = np.array([[fx, 0, shape[1] / 2], [0, fx, shape[0] / 2], [0, 0, 1.0]])
    cells = rng.permutation(cols * cols)[:n]
    poses_w, meshes = [], []
    for k, c in enumerate(cells):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        x = (c % cols - (cols - 1) / 2) * pitch + rng.uniform(-0.15, 0.15) * pitch
        y = (c // cols - (cols - 1) / 2) * pitch + rng.uniform(-0.15, 0.15) * pitch
        z = 0.0
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [x, y, z]
        m = o3d.geometry.TriangleMesh(mesh)
        m.transform(T)
        # rest the instance on the floor; every other one floats over its neighbours (occluding them)
        dz = -np.asarray(m.vertices)[:, 2].min() + rng.uniform(0.0, 0.6) * diam * (k % 2)
        m.translate([0.0, 0.0, dz])
        T[2, 3] += dz
        poses_w.append(T)
        meshes.append(m)
    pts, gidx, hit, T_wc = render(meshes, size + 0.2, K=K, shape=shape, height=height, noise=noise, rng=rng,
                                  walls=0.6 * diam if walls else 0.0)
    # visible fraction: pixels seen in the pile / pixels seen when the instance is alone
    vis = np.zeros(n)
    for k in range(n):
        _, _, hk, _ = render([meshes[k]], size + 0.2, K=K, shape=shape, height=height, rng=rng)
        alone = int((hk >= 0).sum())
        vis[k] = float((hit == k).sum()) / alone if alone else 0.0
    T_cw = np.linalg.inv(T_wc)
    poses_c = [T_cw @ T for T in poses_w]
    return SynthScene(points=pts, grid_index=gidx, shape=tuple(shape), poses=poses_c, visible=vis)
