"""Workspace and tool-orientation checks applied before every motion command, for every driver."""
from __future__ import annotations

import numpy as np

from cellctl.errors import MotionRefused


def check_target(T_base_tool: np.ndarray, workspace) -> None:
    """Raise MotionRefused (with the reason) when a tool target lies outside the workspace box
    or its z axis leaves the orientation cone. ``workspace`` is a WorkspaceConfig."""
    T = np.asarray(T_base_tool, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise MotionRefused("target is not a finite 4x4 transform")
    p = T[:3, 3]
    lo, hi = np.asarray(workspace.min), np.asarray(workspace.max)
    for i, axis in enumerate("xyz"):
        if not lo[i] <= p[i] <= hi[i]:
            raise MotionRefused(
                f"target {axis}={p[i]:.3f} m outside workspace [{lo[i]:.3f}, {hi[i]:.3f}] m")
    axis = np.asarray(workspace.cone_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    z = T[:3, 2] / np.linalg.norm(T[:3, 2])
    ang = np.degrees(np.arccos(np.clip(z @ axis, -1.0, 1.0)))
    if ang > workspace.tool_cone_deg + 1e-9:
        raise MotionRefused(f"tool z axis {ang:.1f} deg from the allowed direction (max {workspace.tool_cone_deg:.1f} deg)")
