"""Depalletize: detect boxes of the requested size, pick the safest one, place it at the drop pose,
re-perceive, repeat until the requested count (or every box) is done."""
from __future__ import annotations

import logging
import time

import numpy as np
from cellctl.tasks.base import Perception, StepResult, TaskContext

from cellctl.errors import PerceptionFailed
from cellctl.geometry import T_to_json, ur_pose_to_T

log = logging.getLogger(__name__)


def _detect(frame, T_base_camera, box_size, cfg):
    """Boxes in the base frame: the full detector when present, else the simple top-face finder."""
    try:
        from cellctl.vision.boxes import detect_boxes
    except ImportError:
        detect_boxes = None
    if detect_boxes is not None:
        return list(detect_boxes(frame.depth, frame.intrinsics, tuple(box_size), T_base_camera=T_base_camera,
                                 intensity=frame.intensity))
    from cellctl.vision.toplayer import find_top_faces
    return find_top_faces(frame.depth, frame.intrinsics, T_base_camera, box_size,
                          size_tol=cfg.tasks.depalletize.size_tolerance)


def _plausible(boxes, frame, T_base_camera, box_size):
    """Boxes whose height fits what they stand on (cellctl.vision.boxsupport), and the refused
    ones as [{"T": 4x4 list, "reason": str}]; detections without a pose and size pass unchecked."""
    if not boxes or not all(hasattr(b, "T") and hasattr(b, "size") for b in boxes):
        return boxes, []
    from cellctl.vision.boxsupport import verify_support

    chk = verify_support(boxes, frame.depth, frame.intrinsics, T_base_camera=T_base_camera,
                         box_size=tuple(box_size))
    refused = []
    for b, why in chk.rejected:
        log.info("box at %s refused: %s", np.round(np.asarray(b.T)[:3, 3], 3).tolist(), why)
        refused.append({"T": T_to_json(np.asarray(b.T)), "reason": why})
    return chk.kept, refused


def _plan(boxes, dcfg, tool_T):
    """Order (highest first, then nearest the robot) and grasp poses; uses the full planner when present."""
    try:
        from cellctl.vision.pickplan import plan_picks
    except ImportError:
        plan_picks = None
    if plan_picks is not None:
        out = []
        for p in plan_picks(boxes, approach_height=dcfg.approach_height):
            if not p.ok:
                log.info("box at %s refused: %s", np.round(p.box.T[:3, 3], 3).tolist(), p.reason)
                continue
            grasp = _nearest_yaw(np.asarray(p.T_base_tool), tool_T)
            app = grasp.copy()
            app[:3, 3] = np.asarray(p.T_approach)[:3, 3]
            out.append((p.box, grasp, app))
        return out
    out = []
    for b in sorted(boxes, key=lambda b: (-round(b.T[2, 3], 2), float(np.linalg.norm(b.T[:2, 3])))):
        grasp = grasp_pose(b.T, b.size[2], tool_T)
        app = grasp.copy()
        app[2, 3] += dcfg.approach_height
        out.append((b, grasp, app))
    return out


def _nearest_yaw(T: np.ndarray, tool_T: np.ndarray | None) -> np.ndarray:
    """Of a suction grasp and its 180-deg twin about the tool z axis, the one nearer the current yaw."""
    twin = T.copy()
    twin[:3, 0], twin[:3, 1] = -T[:3, 0], -T[:3, 1]
    if tool_T is None:
        return T
    return max((T, twin), key=lambda G: float(G[:3, 0] @ tool_T[:3, 0]))


def grasp_pose(T_base_box: np.ndarray, height: float, tool_T: np.ndarray | None = None) -> np.ndarray:
    """Suction grasp on the top-face centre: tool z into the box (down), tool x along the length;
    of the two yaw-equivalent grasps the one nearer the current tool yaw is chosen."""
    bx, by, bz = T_base_box[:3, 0], T_base_box[:3, 1], T_base_box[:3, 2]
    cands = []
    for s in (1.0, -1.0):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = s * bx, -s * by, -bz
        T[:3, 3] = T_base_box[:3, 3] + bz * height / 2
        cands.append(T)
    if tool_T is None:
        return cands[0]
    return max(cands, key=lambda T: float(T[:3, 0] @ tool_T[:3, 0]))


class DepalletizeTask:
    name = "depalletize"

    @staticmethod
    def validate_params(params: dict, config) -> dict:
        unknown = set(params) - {"box_size", "count", "pallet"}
        if unknown:
            raise ValueError(f"unknown params: {', '.join(sorted(unknown))}")
        bs = params.get("box_size")
        if bs is None:
            raise ValueError("params.box_size is required: [L, W, H] in metres")
        if not isinstance(bs, list) or len(bs) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in bs):
            raise ValueError("params.box_size must be [L, W, H], three numbers in metres")
        if any(v <= 0 for v in bs):
            raise ValueError("params.box_size values must be positive (metres)")
        if any(v > 3.0 for v in bs):
            raise ValueError("params.box_size values must be at most 3 m (metres, not millimetres)")
        L, W, H = sorted(bs[:2], reverse=True) + [bs[2]]
        count = params.get("count")
        if count is not None and (not isinstance(count, int) or isinstance(count, bool) or count < 1
                                  or count > config.tasks.depalletize.max_boxes):
            raise ValueError(f"params.count must be an integer 1..{config.tasks.depalletize.max_boxes}")
        out = {"box_size": [float(L), float(W), float(H)], "count": count}
        if "pallet" in params:
            if not isinstance(params["pallet"], str) or len(params["pallet"]) > 128:
                raise ValueError("params.pallet must be a string id")
            out["pallet"] = params["pallet"]
        return out

    def __init__(self, ctx: TaskContext):
        self.cfg = ctx.config.tasks.depalletize
        self.picked = 0
        self.count = ctx.params.get("count")
        self.finished = False
        if ctx.robot is None or ctx.gripper is None:
            raise PerceptionFailed("depalletize needs a robot and a gripper")
        if self.cfg.home_joints is not None:
            ctx.step("home", {"q": self.cfg.home_joints},
                     lambda: ctx.robot.move_j(self.cfg.home_joints, speed=1.0, accel=1.5))

    def perceive(self, ctx: TaskContext) -> Perception:
        f = ctx.frame
        if f is None or f.depth is None or f.intrinsics is None:
            return Perception(False, reason="no organized depth frame from the camera")
        if ctx.T_base_camera is None:
            return Perception(False, reason="no camera-to-base transform")
        t0 = time.perf_counter()
        boxes = _detect(f, ctx.T_base_camera, ctx.params["box_size"], ctx.config)
        boxes, rejected = _plausible(boxes, f, ctx.T_base_camera, ctx.params["box_size"])
        if self.cfg.pallet_roi_min is not None:
            lo, hi = np.asarray(self.cfg.pallet_roi_min), np.asarray(self.cfg.pallet_roi_max)
            boxes = [b for b in boxes if np.all(b.T[:3, 3] >= lo) and np.all(b.T[:3, 3] <= hi)]
        ms = (time.perf_counter() - t0) * 1000
        log.info("detected %d boxes in %.0f ms (%d refused by the support check)", len(boxes), ms, len(rejected))
        return Perception(True, objects=boxes, info={"detect_ms": ms, "rejected": rejected})

    def execute(self, ctx: TaskContext, p: Perception) -> StepResult:
        want = self.count
        if not p.objects:
            self.finished = True
            if want is not None and self.picked < want:
                return StepResult(False, reason=f"expected {want} boxes, found only {self.picked}")
            return StepResult(True)
        robot, grip = ctx.robot, ctx.gripper
        plans = _plan(p.objects, self.cfg, robot.tcp_pose())
        if not plans:
            self.finished = True
            return StepResult(False, reason=f"{len(p.objects)} boxes seen but none can be picked safely")
        box, grasp, approach = plans[0]
        t0 = time.monotonic()
        sp, ac, asp = self.cfg.speed, self.cfg.accel, self.cfg.approach_speed
        lift = grasp.copy()
        lift[2, 3] += self.cfg.lift_height
        drop = ur_pose_to_T(self.cfg.drop_pose)
        drop_above = drop.copy()
        drop_above[2, 3] += 0.10
        J = T_to_json
        ctx.step("approach", {"T": J(approach)}, lambda: robot.move_l(approach, speed=sp, accel=ac))
        ctx.step("descend", {"T": J(grasp)}, lambda: robot.move_l(grasp, speed=asp, accel=ac))
        g = ctx.step("grip", {}, lambda: grip.grip())
        if not getattr(g, "holding", False):
            ctx.step("release", {}, lambda: grip.open())
            ctx.step("retreat", {"T": J(approach)}, lambda: robot.move_l(approach, speed=asp, accel=ac))
            self.finished = True
            return StepResult(False, reason=f"grasp failed on box at {np.round(box.T[:3, 3], 3).tolist()}: "
                                            f"{getattr(g, 'detail', '')}")
        ctx.step("lift", {"T": J(lift)}, lambda: robot.move_l(lift, speed=asp, accel=ac))
        ctx.step("transfer", {"T": J(drop_above)}, lambda: robot.move_l(drop_above, speed=sp, accel=ac))
        ctx.step("place", {"T": J(drop)}, lambda: robot.move_l(drop, speed=asp, accel=ac))
        ctx.step("release", {}, lambda: grip.open())
        ctx.step("retreat", {"T": J(drop_above)}, lambda: robot.move_l(drop_above, speed=asp, accel=ac))
        self.picked += 1
        ctx.report({"index": self.picked, "T_base_box": J(box.T), "size": list(map(float, box.size)),
                    "score": float(box.score), "T_base_tool_grasp": J(grasp), "cycle_s": round(time.monotonic() - t0, 3),
                    "seen": len(p.objects)})
        if want is not None and self.picked >= want:
            self.finished = True
        return StepResult(True)

    def done(self, ctx: TaskContext) -> bool:
        return self.finished
