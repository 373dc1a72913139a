"""`pick` task: recognise instances of a part, choose the best pickable one and pick it.

The choice weighs the recognition confidence, the height of the part (top of the pile first)
and a free approach: no scene point other than the part itself may lie in the gripper's
cylinder along the approach path. Every motion is journaled through ``ctx.step``.
"""
from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from cellctl.errors import MotionRefused
from cellctl.safety import check_target
from cellctl.tasks.base import Perception, StepResult, TaskContext
from cellctl.tasks.recognize import _jsonable, _num, recognize_in_frame, validate_recognition_params

log = logging.getLogger(__name__)


def _matrix(params: dict, key: str):
    v = params.get(key)
    if v is None:
        return None
    try:
        T = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be a 4x4 matrix (row-major list of 4 lists)") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{key} must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{key} must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return T


def top_down_grasp(T_base_model: np.ndarray, model_points: np.ndarray, radius: float,
                   prefer_x: np.ndarray | None = None) -> np.ndarray:
    """Default grasp: tool z pointing down (base -z) on the highest model point within ``radius``
    metres (horizontally) of the part's centre; tool x along the part's x projected on the floor,
    turned by 180 deg (a two-finger grasp is the same) to stay within 90 deg of ``prefer_x``
    (the tool's current x: the wrist turns least)."""
    P = model_points @ T_base_model[:3, :3].T + T_base_model[:3, 3]
    c = P.mean(0)
    near = np.hypot(P[:, 0] - c[0], P[:, 1] - c[1]) <= radius
    z_top = P[near, 2].max() if near.any() else P[:, 2].max()
    x = T_base_model[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    if prefer_x is not None and float(np.dot(x, prefer_x)) < 0:
        x = -x
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, [c[0], c[1], z_top]
    return T


def approach_blocked(scene_base: np.ndarray, own: np.ndarray, T_base_tool: np.ndarray, length: float,
                     radius: float, clearance: float) -> int:
    """Scene points (base frame) other than the part's own (mask ``own``) inside the gripper
    cylinder of ``radius`` metres along -tool z from ``clearance`` to ``length`` metres."""
    d = scene_base - T_base_tool[:3, 3]
    back = -(d @ T_base_tool[:3, 2])
    radial = np.linalg.norm(d + back[:, None] * T_base_tool[:3, 2], axis=1)
    inside = (back > clearance) & (back < length) & (radial < radius) & ~own
    return int(inside.sum())


class PickTask:
    """Pick the best pickable instance of ``params.model``.

    Params: model, units, method, max_instances, min_score (as recognize); T_model_grasp (4x4, the
    tool pose in the model frame; default a top-down grasp on the part's top), approach (m, 0.10),
    lift (m, 0.10), speed (m/s, 0.25), gripper_radius (m, 0.03), force (gripper force, optional),
    T_base_place (4x4, optional place pose of the tool), count (parts to pick, 1)."""

    name = "pick"
    PARAMS = {"model", "units", "method", "max_instances", "min_score", "T_model_grasp", "approach", "lift",
              "speed", "gripper_radius", "force", "T_base_place", "count"}

    def __init__(self, ctx: TaskContext) -> None:
        self.ctx = ctx
        self.picked = 0
        self.empty = False

    @staticmethod
    def validate_params(params: dict, config: Any) -> dict:
        p = validate_recognition_params(params, PickTask.PARAMS)
        p["T_model_grasp"] = _matrix(params, "T_model_grasp")
        p["T_base_place"] = _matrix(params, "T_base_place")
        p["approach"] = _num(params, "approach", 0.10, 0.01, 0.5)
        p["lift"] = _num(params, "lift", 0.10, 0.0, 0.5)
        cap = float(config.robot.max_speed_l) if getattr(config, "robot", None) is not None and hasattr(config.robot, "max_speed_l") else 1.0
        p["speed"] = _num(params, "speed", min(0.25, cap), 0.001, cap)
        p["gripper_radius"] = _num(params, "gripper_radius", 0.03, 0.001, 0.3)
        p["count"] = _num(params, "count", 1, 1, 1000, int)
        f = params.get("force")
        if f is not None and (isinstance(f, bool) or not isinstance(f, (int, float)) or not math.isfinite(f) or f < 0):
            raise ValueError("force must be a non-negative number")
        p["force"] = f
        if config is not None and p["T_base_place"] is not None:
            try:
                check_target(p["T_base_place"], config.workspace)
            except MotionRefused as e:
                raise ValueError(f"T_base_place refused: {e}") from None
        return p

    def perceive(self, ctx: TaskContext) -> Perception:
        p = ctx.params
        if ctx.T_base_camera is None:
            return Perception(ok=False, reason="pick needs the camera calibration (T_base_camera)")
        frame, model, found, ms = recognize_in_frame(ctx, p)
        if not found:
            self.empty = True
            return Perception(ok=False, reason="no instance of the model found", frame=frame, info={"time_ms": ms})
        T_bc = np.asarray(ctx.T_base_camera, dtype=float)
        scene = np.asarray(frame.points, dtype=np.float64) @ T_bc[:3, :3].T + T_bc[:3, 3]
        from scipy.spatial import cKDTree

        tree = cKDTree(scene)
        ws = ctx.config.workspace if ctx.config is not None else None
        prefer_x = None
        if ctx.robot is not None:
            try:
                prefer_x = np.asarray(ctx.robot.tcp_pose())[:3, 0]
            except Exception as e:  # the choice still works without it
                log.info("tool pose not available: %s", e)
        heights = np.array([o["T_base_model"][:3, :3] @ model.centre + o["T_base_model"][:3, 3] for o in found])[:, 2]
        hspan = max(float(np.ptp(heights)), 1e-6)
        cands = []
        for o, h in zip(found, heights):
            T_bm = o["T_base_model"]
            T_bt = T_bm @ p["T_model_grasp"] if p["T_model_grasp"] is not None else \
                top_down_grasp(T_bm, model.dense, p["gripper_radius"], prefer_x)
            T_app = T_bt.copy()
            T_app[:3, 3] -= p["approach"] * T_bt[:3, 2]
            why = ""
            try:
                if ws is not None:
                    check_target(T_bt, ws)
                    check_target(T_app, ws)
            except MotionRefused as e:
                why = f"unreachable: {e}"
            own = np.zeros(len(scene), dtype=bool)
            P = model.dense @ T_bm[:3, :3].T + T_bm[:3, 3]
            for idx in tree.query_ball_point(P, r=1.5 * model.step, return_sorted=False):
                own[idx] = True
            blocked = approach_blocked(scene, own, T_bt, p["approach"] + 0.05, p["gripper_radius"], model.step)
            if not why and blocked > 5:
                why = f"approach blocked by {blocked} points"
            rank = 0.7 * o["score"] + 0.3 * (h - heights.min()) / hspan
            cands.append({**o, "T_base_tool": T_bt, "T_base_approach": T_app, "rank": rank,
                          "blocked": blocked, "refused": why})
        ok = [c for c in cands if not c["refused"]]
        if not ok:
            reasons = "; ".join(c["refused"] for c in cands)
            return Perception(ok=False, reason=f"no pickable instance ({reasons})", frame=frame,
                              objects=cands, info={"time_ms": ms})
        ok.sort(key=lambda c: -c["rank"])
        return Perception(ok=True, objects=ok, frame=frame, info={"time_ms": ms, "candidates": len(cands)})

    def _step(self, ctx: TaskContext, name: str, detail: dict, fn):
        if ctx.step is None:
            return fn()
        return ctx.step(name, detail, fn)

    def execute(self, ctx: TaskContext, perception: Perception) -> StepResult:
        if not perception.ok:
            return StepResult(ok=False, reason=perception.reason)
        p = ctx.params
        best = perception.objects[0]
        robot, grip = ctx.robot, ctx.gripper
        if robot is None or grip is None:
            return StepResult(ok=False, reason="pick needs a robot and a gripper")
        v, T_app, T_bt = p["speed"], best["T_base_approach"], best["T_base_tool"]
        T_lift = T_bt.copy()
        T_lift[:3, 3] += np.array([0.0, 0.0, p["lift"]])

        def pose(T):
            return {"T_base_tool": np.asarray(T).round(6).tolist()}

        self._step(ctx, "open", {}, grip.open)
        self._step(ctx, "approach", pose(T_app), lambda: robot.move_l(T_app, speed=v))
        self._step(ctx, "descend", pose(T_bt), lambda: robot.move_l(T_bt, speed=min(v, 0.1)))
        kw = {"force": p["force"]} if p["force"] is not None else {}
        res = self._step(ctx, "grip", kw, lambda: grip.grip(**kw))
        held = bool(getattr(res, "holding", False))
        self._step(ctx, "lift", pose(T_lift), lambda: robot.move_l(T_lift, speed=v))
        if not held:
            return StepResult(ok=False, reason="gripper reports no part after grasp",
                              items=[_jsonable({k: best[k] for k in ("T_base_model", "T_base_tool", "score")})])
        if p["T_base_place"] is not None:
            T_pl = p["T_base_place"]
            T_pa = T_pl.copy()
            T_pa[:3, 3] += np.array([0.0, 0.0, p["approach"]])
            self._step(ctx, "place_approach", pose(T_pa), lambda: robot.move_l(T_pa, speed=v))
            self._step(ctx, "place", pose(T_pl), lambda: robot.move_l(T_pl, speed=min(v, 0.1)))
            self._step(ctx, "release", {}, grip.open)
            self._step(ctx, "retreat", pose(T_pa), lambda: robot.move_l(T_pa, speed=v))
        self.picked += 1
        item = _jsonable({"T_base_model": best["T_base_model"], "T_base_tool": T_bt, "score": best["score"],
                          "fitness": best["fitness"], "placed": p["T_base_place"] is not None})
        if ctx.report is not None:
            ctx.report(item)
        return StepResult(ok=True, items=[item])

    def done(self, ctx: TaskContext) -> bool:
        return self.empty or self.picked >= ctx.params.get("count", 1)
