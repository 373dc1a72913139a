"""Ray-cast renderer for the simulated ToF camera: depth, incidence and albedo of the world, with the
Open3D scene cached while the world's geometry is unchanged."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from cellctl.frame import Intrinsics

# diffuse reflectance at the ToF wavelength (~940 nm), by kind of surface
ALBEDO = {"floor": 0.25, "pallet": 0.45, "box": 0.7, "board_white": 0.85, "board_black": 0.05}


@dataclass
class Render:
    """One exact rendering. depth: H x W float32 metres along z (0 = no hit); cos_inc: cosine of the
    angle between the ray and the surface normal; albedo: reflectance 0..1; T_base_camera: 4x4."""

    depth: np.ndarray
    cos_inc: np.ndarray
    albedo: np.ndarray
    T_base_camera: np.ndarray


def _board(world):
    spec = (world.extra or {}).get("board") if isinstance(world.extra, dict) else None
    if not spec:
        return None, None
    try:
        from cellctl.drivers.sim import board as board_mod
    except ImportError:
        return None, None
    return spec, board_mod


def geometry_key(world, T_base_tool=None) -> str:
    """Hash of everything that changes the scene's triangles (boxes, pallet, floor, board)."""
    h = hashlib.sha1()
    h.update(np.asarray([world.floor_z, *world.pallet_center, *world.pallet_size, world.pallet_yaw], float).tobytes())
    for b in world.boxes:
        h.update(np.asarray(b.size, float).tobytes())
        h.update(np.asarray(b.T, float).tobytes())
    spec, _ = _board(world)
    if spec:
        h.update(repr(sorted((k, str(v)) for k, v in spec.items())).encode())
        if "T_tool_board" in spec and T_base_tool is not None:
            h.update(np.asarray(T_base_tool, float).tobytes())
    return h.hexdigest()


class ToFRenderer:
    """Renders a World from a camera pose. Rebuilds the ray-casting scene only when the world's
    geometry changes; viewing rays are computed once per intrinsics."""

    def __init__(self, intr: Intrinsics):
        self.intr = intr
        v, u = np.indices((intr.height, intr.width), dtype=np.float32)
        self._d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
        self._key = None
        self._scene = None
        self._albedo_by_geom = np.zeros(0, np.float32)
        self._board = None
        self._pose_key = None
        self._rays = None
        self._dn = None
        self.scene_builds = 0

    def _build(self, world, T_base_tool):
        import open3d as o3d

        meshes = world.meshes()
        albedo = [ALBEDO["floor"], ALBEDO["pallet"]] + [ALBEDO["box"]] * (len(meshes) - 2)
        spec, board_mod = _board(world)
        self._board = None
        if spec:
            T_base_board = board_mod.board_pose_in_base(spec, T_base_tool)
            meshes.append(board_mod.board_mesh(spec, T_base_board))
            albedo.append(ALBEDO["board_white"])
            self._board = (spec, board_mod, T_base_board, len(meshes) - 1)
        scene = o3d.t.geometry.RaycastingScene()
        for m in meshes:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        self._scene = scene
        self._albedo_by_geom = np.asarray(albedo + [0.0], np.float32)
        self.scene_builds += 1

    def render(self, world, T_base_camera: np.ndarray, T_base_tool: np.ndarray | None = None) -> Render:
        """Exact ray cast of ``world`` seen from ``T_base_camera`` (4x4, metres)."""
        import open3d as o3d

        key = geometry_key(world, T_base_tool)
        if key != self._key:
            self._build(world, T_base_tool)
            self._key = key
        T = np.asarray(T_base_camera, dtype=np.float64)
        h, w = self.intr.height, self.intr.width
        pose_key = T.tobytes()
        if pose_key != self._pose_key:          # a fixed (eye-to-hand) camera builds its rays once
            d_base = (self._d_cam.reshape(-1, 3) @ T[:3, :3].astype(np.float32).T).reshape(h, w, 3)
            o = np.broadcast_to(T[:3, 3].astype(np.float32), d_base.shape)
            self._rays = o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d_base], axis=-1).reshape(-1, 6)))
            self._dn = d_base / np.linalg.norm(d_base, axis=-1, keepdims=True)
            self._pose_key = pose_key
        ans = self._scene.cast_rays(self._rays)
        t = ans["t_hit"].numpy().reshape(h, w)
        n = ans["primitive_normals"].numpy().reshape(h, w, 3)
        gid = ans["geometry_ids"].numpy().reshape(h, w).astype(np.int64)
        hit = np.isfinite(t)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        cos_inc = np.abs(np.einsum("ijk,ijk->ij", n, self._dn)).astype(np.float32)
        cos_inc[~hit] = 0
        gid = np.where(hit, np.clip(gid, 0, len(self._albedo_by_geom) - 2), len(self._albedo_by_geom) - 1)
        albedo = self._albedo_by_geom[gid]
        if self._board is not None:
            spec, board_mod, T_base_board, board_gid = self._board
            img, mask = board_mod.render_board_intensity(spec, T_base_board, T, self.intr)
            on = mask & (gid == board_gid)
            lo, hi = ALBEDO["board_black"], ALBEDO["board_white"]
            albedo = albedo.copy()
            albedo[on] = lo + (hi - lo) * img[on].astype(np.float32) / 255.0
        return Render(depth, cos_inc, albedo.astype(np.float32), T)
