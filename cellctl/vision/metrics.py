"""Pose error measures for tests and benchmarks: rotation / translation error, symmetry-aware error,
axis error, ADD and ADD-S (BOP conventions). Poses are 4x4 T_scene_model, metres."""
from __future__ import annotations

import math

import numpy as np


def rotation_error_deg(T, T_true) -> float:
    """Angle (degrees) of R_true^T R."""
    R = np.asarray(T_true, dtype=float)[:3, :3].T @ np.asarray(T, dtype=float)[:3, :3]
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))


def translation_error(T, T_true) -> float:
    """Distance (metres) between the translations."""
    return float(np.linalg.norm(np.asarray(T, dtype=float)[:3, 3] - np.asarray(T_true, dtype=float)[:3, 3]))


def pose_error(T, T_true) -> tuple[float, float]:
    """(rotation error degrees, translation error metres)."""
    return rotation_error_deg(T, T_true), translation_error(T, T_true)


def axis_error_deg(T, T_true, axis: int = 2) -> float:
    """Angle (degrees) between the model's ``axis`` (0 x, 1 y, 2 z) in both poses."""
    a = np.asarray(T, dtype=float)[:3, axis]
    b = np.asarray(T_true, dtype=float)[:3, axis]
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b)))))


def symmetric_pose_error(T, T_true, symmetries=(), continuous_axis=None) -> tuple[float, float]:
    """Pose error up to the model's symmetries.

    ``symmetries``: model-frame transforms S (4x4) with the model invariant under S; the error is
    the smallest over T_true @ S (and the identity). ``continuous_axis``: (axis unit vector, point)
    in the model frame for a body of revolution; then the rotation error is the axis angle and the
    translation error that of the point on the axis."""
    if continuous_axis is not None:
        ax, pt = (np.asarray(v, dtype=float) for v in continuous_axis)
        T, G = np.asarray(T, dtype=float), np.asarray(T_true, dtype=float)
        a, b = T[:3, :3] @ ax, G[:3, :3] @ ax
        ang = math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b)))))
        return ang, float(np.linalg.norm((T[:3, :3] @ pt + T[:3, 3]) - (G[:3, :3] @ pt + G[:3, 3])))
    best = pose_error(T, T_true)
    for S in symmetries:
        e = pose_error(T, np.asarray(T_true, dtype=float) @ np.asarray(S, dtype=float))
        if e[0] + 1e3 * e[1] < best[0] + 1e3 * best[1]:
            best = e
    return best


def add(T, T_true, model_points) -> float:
    """ADD: mean distance (metres) between model points under both poses."""
    P = np.asarray(model_points, dtype=float)
    T, G = np.asarray(T, dtype=float), np.asarray(T_true, dtype=float)
    return float(np.mean(np.linalg.norm((P @ T[:3, :3].T + T[:3, 3]) - (P @ G[:3, :3].T + G[:3, 3]), axis=1)))


def adds(T, T_true, model_points) -> float:
    """ADD-S: mean distance (metres) from each model point under T to the nearest under T_true."""
    from scipy.spatial import cKDTree

    P = np.asarray(model_points, dtype=float)
    T, G = np.asarray(T, dtype=float), np.asarray(T_true, dtype=float)
    d, _ = cKDTree(P @ G[:3, :3].T + G[:3, 3]).query(P @ T[:3, :3].T + T[:3, 3])
    return float(np.mean(d))
