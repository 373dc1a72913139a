"""Calibration pose planning: views of the board from many directions, with diverse rotation axes,
turned into robot tool poses that stay inside the workspace.

The board frame is OpenCV's (z into the board); the camera looks at the board centre from its
printed (-z) side, tilted by up to ``max_tilt_deg`` from the board normal, rolled about its optical
axis by up to ``max_roll_deg``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.geometry import inv_T, make_T


@dataclass
class PlanLimits:
    """Workspace box (base frame, m) and tool cone (tool z within cone_deg of cone_axis)."""

    min: tuple = (-1.3, -1.3, -0.5)
    max: tuple = (1.3, 1.3, 1.2)
    cone_axis: tuple = (0.0, 0.0, -1.0)
    cone_deg: float = 180.0

    @classmethod
    def from_workspace(cls, ws) -> "PlanLimits":
        return cls(tuple(ws.min), tuple(ws.max), tuple(ws.cone_axis), float(ws.tool_cone_deg))

    def allows(self, T_base_tool: np.ndarray) -> bool:
        p = T_base_tool[:3, 3]
        if np.any(p < np.asarray(self.min)) or np.any(p > np.asarray(self.max)):
            return False
        a = np.asarray(self.cone_axis, float)
        c = float(T_base_tool[:3, 2] @ a) / np.linalg.norm(a)
        return np.degrees(np.arccos(np.clip(c, -1, 1))) <= self.cone_deg + 1e-9


def look_at_board(center: np.ndarray, view_dir: np.ndarray, distance: float, roll: float) -> np.ndarray:
    """T_target_camera: camera at ``distance`` (m) from ``center`` (board frame), optical axis along
    ``view_dir`` (unit, board frame, pointing into the board), rolled by ``roll`` (rad)."""
    z = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ Rotation.from_rotvec([0, 0, roll]).as_matrix()
    return make_T(R, np.asarray(center, float) - distance * z)


def board_views(n: int, center: np.ndarray, *, distance: tuple[float, float] = (0.35, 0.6),
                max_tilt_deg: float = 35.0, min_tilt_deg: float = 8.0, max_roll_deg: float = 45.0,
                seed: int = 0) -> list[np.ndarray]:
    """n camera poses T_target_camera around the board: tilt directions spread by the golden angle,
    tilt, roll and distance spread over their ranges (shuffled by ``seed``), so that the relative
    rotations between views turn about many different axes."""
    rng = np.random.default_rng(seed)
    golden = np.pi * (3 - np.sqrt(5))
    out = []
    fr = (np.arange(n) + 0.5) / n
    tilts = np.radians(min_tilt_deg + (max_tilt_deg - min_tilt_deg) * np.sqrt(rng.permutation(fr)))
    rolls = np.radians(max_roll_deg) * (2 * rng.permutation(fr) - 1)
    dists = distance[0] + (distance[1] - distance[0]) * rng.permutation(fr)
    phase = rng.uniform(0, 2 * np.pi)
    for k in range(n):
        phi = phase + k * golden
        th = tilts[k]
        v = np.array([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)])
        out.append(look_at_board(center, v, dists[k], rolls[k]))
    return out


def plan_poses(n: int, mode: str, *, T_base_target: np.ndarray | None = None, T_tool_camera: np.ndarray | None = None,
               T_base_camera: np.ndarray | None = None, T_tool_target: np.ndarray | None = None,
               board_center: np.ndarray | None = None, limits: PlanLimits | None = None,
               distance: tuple[float, float] = (0.35, 0.6), max_tilt_deg: float = 35.0,
               max_roll_deg: float = 45.0, seed: int = 0) -> list[np.ndarray]:
    """Robot poses T_base_tool for a calibration run, inside ``limits``.

    eye-in-hand: needs the approximate board pose T_base_target and camera mount T_tool_camera.
    eye-to-hand: needs the approximate camera pose T_base_camera and board mount T_tool_target.
    Candidates failing the workspace checks are skipped; raises ValueError when fewer than n fit.
    """
    limits = limits or PlanLimits()
    board_center = np.zeros(3) if board_center is None else np.asarray(board_center, float)
    if mode == "eye-in-hand":
        if T_base_target is None or T_tool_camera is None:
            raise ValueError("eye-in-hand planning needs T_base_target and T_tool_camera")
        to_tool = lambda V: T_base_target @ V @ inv_T(T_tool_camera)
    elif mode == "eye-to-hand":
        if T_base_camera is None or T_tool_target is None:
            raise ValueError("eye-to-hand planning needs T_base_camera and T_tool_target")
        to_tool = lambda V: T_base_camera @ inv_T(V) @ inv_T(T_tool_target)
    else:
        raise ValueError(f"unknown mode {mode!r}")
    out: list[np.ndarray] = []
    for attempt in range(6):
        views = board_views(4 * n, board_center, distance=distance, max_tilt_deg=max_tilt_deg,
                            max_roll_deg=max_roll_deg, seed=seed + 1000 * attempt)
        for V in views:
            T = to_tool(V)
            if limits.allows(T):
                out.append(T)
        if len(out) >= n:
            break
    if len(out) < n:
        raise ValueError(f"only {len(out)} of {n} planned poses fit the workspace; widen the limits or "
                         "reduce the tilt/distance")
    return _spread(out, n)


def _spread(cands: list[np.ndarray], n: int) -> list[np.ndarray]:
    """Greedy farthest-point choice of n poses by rotation angle (keeps the rotation axes varied)."""
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in cands]))
    chosen = [0]
    dmin = (R * R[0].inv()).magnitude()
    while len(chosen) < n:
        k = int(np.argmax(dmin))
        chosen.append(k)
        dmin = np.minimum(dmin, (R * R[k].inv()).magnitude())
    return [cands[k] for k in chosen]


def rotation_diversity(T_base_tool: list[np.ndarray]) -> dict:
    """How well the poses excite hand-eye calibration: the largest and smallest spread of the
    relative-rotation axes (singular values of the stacked axis * angle vectors, degrees) and the
    largest relative rotation (degrees)."""
    R = [T[:3, :3] for T in T_base_tool]
    v = []
    for i in range(len(R)):
        for j in range(i + 1, len(R)):
            v.append(Rotation.from_matrix(R[i].T @ R[j]).as_rotvec())
    if not v:
        return {"axis_spread_deg": [0.0, 0.0, 0.0], "max_relative_rotation_deg": 0.0}
    v = np.degrees(np.array(v))
    s = np.linalg.svd(v / np.sqrt(len(v)), compute_uv=False)
    return {"axis_spread_deg": [float(x) for x in s], "max_relative_rotation_deg": float(np.linalg.norm(v, axis=1).max())}
