"""Motion-target checks shared by the Han's and Modbus arm drivers, run before anything is sent."""
from __future__ import annotations

import math

import numpy as np

from cellctl.errors import MotionRefused
from cellctl.geometry import T_from_json
from cellctl.safety import check_segment, check_target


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


def _inside(T_base_tool, workspace) -> bool:
    try:
        check_target(T_base_tool, workspace)
    except MotionRefused:
        return False
    return True


def check_linear_path(name: str, T_from, T_to, workspace) -> None:
    """MotionRefused when a linear move from T_from to T_to (4x4, metres; positions on the line,
    orientation by slerp) leaves ``workspace`` on the way: the tool cone is not convex along a
    slerp. Checked at every 5 deg of rotation (at least every tenth of the way), and only when the
    start lies inside, so that an arm found outside can be moved back in."""
    if not _inside(T_from, workspace):
        return
    A, B = np.asarray(T_from, dtype=float), np.asarray(T_to, dtype=float)
    cos_angle = np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    steps = max(10, math.ceil(math.degrees(math.acos(cos_angle)) / 5.0))
    try:
        check_segment(A, B, workspace, steps=steps)
    except MotionRefused as e:
        raise MotionRefused(f"{name}: {e}") from None


def check_joint_path(name: str, fk, q_from, q_to, workspace, *, max_step: float = math.radians(5.0)) -> None:
    """MotionRefused when a joint move from q_from to q_to (radians; joints interpolated linearly)
    sweeps the tool out of ``workspace`` on the way: ``fk`` (joints -> T_base_tool, metres) is
    checked every ``max_step`` radians of the joint that moves most, the end excluded (the caller
    checks it), and only when the start lies inside (an arm found outside can be moved back in)."""
    q_from, q_to = np.asarray(q_from, dtype=float), np.asarray(q_to, dtype=float)
    if not _inside(fk(q_from), workspace):
        return
    n = max(2, math.ceil(float(np.max(np.abs(q_to - q_from))) / max_step))
    for k in range(1, n):
        f = k / n
        try:
            check_target(fk(q_from + f * (q_to - q_from)), workspace)
        except MotionRefused as e:
            raise MotionRefused(f"{name}: joint path leaves the workspace at {f:.0%}: {e}") from None


def near_pose(T_a, T_b, *, tol_m: float = 1e-3, tol_rot: float = 2e-3) -> bool:
    """True when two tool poses (4x4, metres) agree within ``tol_m`` metres and ``tol_rot`` in
    rotation (Frobenius norm of R_a^T R_b - I, about 1.41 x the angle in radians)."""
    A, B = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    dp = np.linalg.norm(A[:3, 3] - B[:3, 3])
    dR = np.linalg.norm(A[:3, :3].T @ B[:3, :3] - np.eye(3))
    return bool(dp < tol_m and dR < tol_rot)
