"""Motion-target checks shared by the Han's and Modbus arm drivers, run before anything is sent."""
from __future__ import annotations

import math

import numpy as np

from cellctl.errors import MotionRefused
from cellctl.geometry import T_from_json
from cellctl.safety import check_target


def pose_target(name: str, T_base_tool, workspace) -> np.ndarray:
    """``T_base_tool`` (4x4, metres) as a float array after the checks: MotionRefused (naming the
    arm ``name``) when it is not numeric, not a finite rigid transform, or outside ``workspace``
    (a WorkspaceConfig: box, hull and tool cone)."""
    try:
        T = np.asarray(T_base_tool, dtype=float)
    except (TypeError, ValueError):
        raise MotionRefused(f"{name}: target is not a 4x4 transform") from None
    check_target(T, workspace)
    try:
        T_from_json(T)
    except ValueError as e:
        raise MotionRefused(f"{name}: {e}") from None
    return T


def joint_target(name: str, q) -> np.ndarray:
    """``q`` as 6 finite joint values (radians); MotionRefused otherwise."""
    try:
        q = np.asarray(q, dtype=float).reshape(6)
    except (TypeError, ValueError):
        raise MotionRefused(f"{name}: joint target must be 6 numbers (radians)") from None
    if not np.all(np.isfinite(q)):
        raise MotionRefused(f"{name}: joint target has non-finite values")
    return q


def check_positive(name: str, what: str, v, cap: float, unit: str) -> None:
    """MotionRefused unless ``v`` (a speed or acceleration in ``unit``) is a finite number in (0, cap]."""
    if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise MotionRefused(f"{name}: {what} must be a positive finite number, got {v!r}")
    if v > cap:
        raise MotionRefused(f"{name}: {what} {v:g} {unit} over the cap {cap:g}")
