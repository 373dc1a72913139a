"""Workspace and tool-orientation checks applied before every motion command, for every driver."""
from __future__ import annotations

import numpy as np

from cellctl.errors import MotionRefused


def _hull_halfspaces(points) -> np.ndarray:
    """Halfspace equations (n x 4, a.x + b <= 0 inside) of the convex hull of >= 4 points (metres)."""
    from scipy.spatial import ConvexHull
    from scipy.spatial import QhullError
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise MotionRefused("workspace hull needs at least 4 points [x, y, z]")
    try:
        return ConvexHull(pts).equations
    except QhullError:
        raise MotionRefused("workspace hull points are degenerate (flat or collinear)") from None


def check_target(T_base_tool: np.ndarray, workspace) -> None:
    """Raise MotionRefused (with the reason) when a tool target lies outside the workspace box,
    outside the optional convex hull (``workspace.hull``: points in the base frame, metres), or its
    z axis leaves the orientation cone. ``workspace`` is a WorkspaceConfig."""
    T = np.asarray(T_base_tool, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise MotionRefused("target is not a finite 4x4 transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise MotionRefused("target rotation is not a proper rotation matrix")
    p = T[:3, 3]
    lo, hi = np.asarray(workspace.min), np.asarray(workspace.max)
    for i, axis in enumerate("xyz"):
        if not lo[i] <= p[i] <= hi[i]:
            raise MotionRefused(
                f"target {axis}={p[i]:.3f} m outside workspace [{lo[i]:.3f}, {hi[i]:.3f}] m")
    hull = getattr(workspace, "hull", None)
    if hull is not None:
        eq = _hull_halfspaces(hull)
        worst = float(np.max(eq[:, :3] @ p + eq[:, 3]))
        if worst > 1e-9:
            raise MotionRefused(f"target [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}] m is {worst * 1000:.0f} mm "
                                f"outside the workspace hull")
    axis = np.asarray(workspace.cone_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    z = T[:3, 2] / np.linalg.norm(T[:3, 2])
    ang = np.degrees(np.arccos(np.clip(z @ axis, -1.0, 1.0)))
    if ang > workspace.tool_cone_deg + 1e-9:
        raise MotionRefused(f"tool z axis {ang:.1f} deg from the allowed direction (max {workspace.tool_cone_deg:.1f} deg)")


def check_segment(T_from: np.ndarray, T_to: np.ndarray, workspace, *, steps: int = 10) -> None:
    """check_target at ``steps`` points along a straight tool move (positions linear, rotations by
    slerp), the end included. Box and hull are convex, so this guards mainly the orientation cone."""
    from scipy.spatial.transform import Rotation, Slerp
    A, B = np.asarray(T_from, dtype=float), np.asarray(T_to, dtype=float)
    check_target(B, workspace)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))
    for f in np.linspace(0.0, 1.0, steps + 1)[1:-1]:
        T = np.eye(4)
        T[:3, :3] = slerp([f]).as_matrix()[0]
        T[:3, 3] = (1 - f) * A[:3, 3] + f * B[:3, 3]
        try:
            check_target(T, workspace)
        except MotionRefused as e:
            raise MotionRefused(f"path leaves the workspace at {f:.0%}: {e}") from None
