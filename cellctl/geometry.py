"""Poses and rigid transforms: 4x4 homogeneous matrices, rotation vectors, units at the edges.

Convention: ``T_a_b`` maps coordinates in frame b to frame a (p_a = T_a_b @ p_b). Metres and
radians inside; millimetres and degrees only at driver and file boundaries.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)


def make_T(R: np.ndarray | None = None, t=None) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a translation (metres)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=float)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply T (4x4) to N x 3 points."""
    pts = np.asarray(pts)
    return pts @ np.asarray(T[:3, :3], dtype=pts.dtype if pts.dtype.kind == "f" else float).T + T[:3, 3]


def rotvec_to_R(rv) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rv, dtype=float)).as_matrix()


def R_to_rotvec(R) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def ur_pose_to_T(pose) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (metres, rotation vector in radians) -> 4x4."""
    p = np.asarray(pose, dtype=float)
    return make_T(rotvec_to_R(p[3:6]), p[:3])


def T_to_ur_pose(T) -> list[float]:
    """4x4 -> UR pose [x, y, z, rx, ry, rz]."""
    T = np.asarray(T, dtype=float)
    return [*map(float, T[:3, 3]), *map(float, R_to_rotvec(T[:3, :3]))]


def hans_pose_to_T(pose_mm_deg) -> np.ndarray:
    """Han's pose [X, Y, Z, RX, RY, RZ] in mm and degrees (fixed-axis XYZ, R = Rz Ry Rx) -> 4x4."""
    p = np.asarray(pose_mm_deg, dtype=float)
    R = Rotation.from_euler("xyz", p[3:6], degrees=True).as_matrix()
    return make_T(R, p[:3] / 1000.0)


def T_to_hans_pose(T) -> list[float]:
    """4x4 -> Han's pose [X, Y, Z, RX, RY, RZ] in mm and degrees."""
    T = np.asarray(T, dtype=float)
    rx, ry, rz = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return [*map(float, T[:3, 3] * 1000.0), float(rx), float(ry), float(rz)]


def rotation_angle(R_a, R_b=None) -> float:
    """Angle (radians) of the relative rotation R_a^T R_b (or of R_a alone)."""
    R = np.asarray(R_a, dtype=float) if R_b is None else np.asarray(R_a, dtype=float).T @ np.asarray(R_b, dtype=float)
    c = (np.trace(R) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


# A rotation written with 4 decimals is orthonormal only to about 3e-4: T_from_json(rounded=True)
# takes such a matrix (files written by other tools) and uses the nearest rotation; 2 decimals or
# a scaled matrix stay refused.
ROUNDED_ORTH_TOL = 1e-3


def orth_error(R) -> float:
    """Largest entry of |R^T R - I| (0 for an exact rotation)."""
    R = np.asarray(R, dtype=float)
    return float(np.abs(R.T @ R - np.eye(3)).max())


def T_from_json(obj, *, rounded: bool = False, where: str = "transform") -> np.ndarray:
    """4x4 row-major nested list -> array, validated (ValueError): finite, last row 0 0 0 1, the
    rotation part a proper rotation to 1e-4. With ``rounded`` (a transform read from a file that
    another tool wrote with few decimals) a rotation orthonormal to ROUNDED_ORTH_TOL is replaced by
    the nearest rotation, with a warning on the ``cellctl.geometry`` logger."""
    T = np.asarray(obj, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"transform must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("transform has non-finite values")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError("transform's last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.linalg.det(R) > 0 and np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        return T
    if rounded and np.linalg.det(R) > 0 and orth_error(R) <= ROUNDED_ORTH_TOL:
        U, _, Vt = np.linalg.svd(R)
        out = T.copy()
        out[:3, :3] = U @ Vt
        log.warning("%s: the rotation is orthonormal only to %.1e (rounded numbers?); using the nearest rotation",
                    where, orth_error(R))
        return out
    raise ValueError("transform's rotation part is not a proper rotation"
                     + (f" (orthonormal only to {orth_error(R):.1e}, det {np.linalg.det(R):.3f})" if rounded else ""))


def T_to_json(T) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T, dtype=float)]


@dataclass(frozen=True)
class Pose:
    """A rigid pose wrapper around a 4x4 matrix (T_parent_child)."""

    T: np.ndarray

    @classmethod
    def from_ur(cls, pose) -> "Pose":
        return cls(ur_pose_to_T(pose))

    def to_ur(self) -> list[float]:
        return T_to_ur_pose(self.T)

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.T[:3, 3])

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.T[:3, :3])

    def __matmul__(self, other: "Pose") -> "Pose":
        return Pose(self.T @ other.T)

    def inv(self) -> "Pose":
        return Pose(inv_T(self.T))
