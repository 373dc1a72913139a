"""`pick_pin` task: locate a pin shaft from its mesh and pick it along its axis.

Pin frame (the derrick seed's convention, and the model frame of the mesh): origin at the centre
of the head's top face, z along the pin axis pointing out of the top face. The grasp: tool z
pointing into the top face (down the axis), turned about the axis to the yaw nearest the
current tool orientation (a round pin grips at any yaw), the tool centre
``grasp_depth`` below the top face. Motion: open, approach (``approach`` m above along the axis),
descend, grip, lift back along the axis by ``lift`` m, then optionally move to ``place_pose``
(UR-style [x, y, z, rx, ry, rz]) and release. Every motion goes through ctx.step (journaled) and
the workspace check.

Params: {"model": path, "units", "min_confidence", "seed", "grasp_depth": m (default 0.01),
"approach": m (0.10), "lift": m (0.10), "speed": m/s (0.25), "approach_speed": m/s (0.05),
"accel": m/s^2 (0.5), "place_pose": [6] optional}.
"""
from __future__ import annotations

import logging

import numpy as np

from cellctl.errors import MotionRefused
from cellctl.geometry import T_to_json, ur_pose_to_T
from cellctl.safety import check_target
from cellctl.tasks.base import Perception, StepResult, TaskContext
from cellctl.tasks.locate import PARAMS as LOCATE_PARAMS
from cellctl.tasks.locate import item_of, perceive_model, validate_model_params

log = logging.getLogger(__name__)

MOTION = {"grasp_depth": (0.01, 0.0, 0.5), "approach": (0.10, 0.005, 1.0), "lift": (0.10, 0.0, 1.0),
          "speed": (0.25, 0.001, 3.0), "approach_speed": (0.05, 0.001, 1.0), "accel": (0.5, 0.01, 10.0)}


def pin_grasp(T_base_pin: np.ndarray, grasp_depth: float, tool_T: np.ndarray | None = None) -> np.ndarray:
    """T_base_tool of the grasp: tool z = -pin z, at ``grasp_depth`` (m) below the top-face centre
    along the axis. Tool x = pin x; with ``tool_T`` (the current T_base_tool) the grasp is turned
    about the pin axis so tool x stays nearest the current tool x (the pin is round: any yaw grips)."""
    T = np.asarray(T_base_pin, dtype=float)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])           # 180 deg about x: z into the pin
    G = T @ flip
    if tool_T is not None:
        z = G[:3, 2]
        x = np.asarray(tool_T, dtype=float)[:3, 0]
        x = x - z * (x @ z)
        if np.linalg.norm(x) > 1e-6:
            x /= np.linalg.norm(x)
            G[:3, 0], G[:3, 1] = x, np.cross(z, x)
    G[:3, 3] = T[:3, 3] - T[:3, 2] * grasp_depth
    return G


def along_axis(T_base_tool: np.ndarray, axis: np.ndarray, distance: float) -> np.ndarray:
    out = np.array(T_base_tool, dtype=float)
    out[:3, 3] = out[:3, 3] + np.asarray(axis) * distance
    return out


class PickPinTask:
    name = "pick_pin"

    @staticmethod
    def validate_params(params: dict, config) -> dict:
        allowed = LOCATE_PARAMS | set(MOTION) | {"place_pose"}
        out = validate_model_params(params, config, allowed, "pick_pin")
        for k, (default, lo, hi) in MOTION.items():
            v = params.get(k, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(f"params.{k} must be a number in [{lo}, {hi}] (metres / m/s)")
            out[k] = float(v)
        pp = params.get("place_pose")
        if pp is not None:
            if (not isinstance(pp, list) or len(pp) != 6
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in pp)):
                raise ValueError("params.place_pose must be [x, y, z, rx, ry, rz] (metres, rotation vector)")
            out["place_pose"] = [float(x) for x in pp]
        return out

    def __init__(self, ctx: TaskContext):
        if ctx.robot is None or ctx.gripper is None:
            from cellctl.errors import PerceptionFailed

            raise PerceptionFailed("pick_pin needs a robot and a gripper")
        self.finished = False

    def perceive(self, ctx: TaskContext) -> Perception:
        return perceive_model(ctx, "pick_pin")

    def execute(self, ctx: TaskContext, p: Perception) -> StepResult:
        obj = p.objects[0]
        prm = ctx.params
        T_pin = np.asarray(obj["T_base_model"])
        axis = T_pin[:3, 2]
        grasp = pin_grasp(T_pin, prm.get("grasp_depth", 0.01), ctx.robot.tcp_pose())
        approach = along_axis(grasp, axis, prm.get("approach", 0.10))
        lift = along_axis(grasp, axis, prm.get("lift", 0.10))
        place = ur_pose_to_T(prm["place_pose"]) if prm.get("place_pose") else None
        ws = ctx.config.workspace
        targets = [("approach", approach), ("grasp", grasp), ("lift", lift)]
        if place is not None:
            targets.append(("place", place))
        for name, T in targets:                      # refuse before any motion
            try:
                check_target(T, ws)
            except MotionRefused as e:
                self.finished = True
                return StepResult(False, reason=f"{name} pose refused: {e}")
        robot, grip, J = ctx.robot, ctx.gripper, T_to_json
        sp, asp, ac = prm.get("speed", 0.25), prm.get("approach_speed", 0.05), prm.get("accel", 0.5)
        ctx.step("open", {}, lambda: grip.open())
        ctx.step("approach", {"T": J(approach)}, lambda: robot.move_l(approach, speed=sp, accel=ac))
        ctx.step("descend", {"T": J(grasp)}, lambda: robot.move_l(grasp, speed=asp, accel=ac))
        g = ctx.step("grip", {}, lambda: grip.grip())
        held = bool(getattr(g, "holding", False))
        if not held:
            ctx.step("release", {}, lambda: grip.open())
            ctx.step("retreat", {"T": J(approach)}, lambda: robot.move_l(approach, speed=asp, accel=ac))
            self.finished = True
            return StepResult(False, reason=f"grip failed on the pin at {np.round(T_pin[:3, 3], 4).tolist()} m: "
                                            f"{getattr(g, 'detail', '')}")
        ctx.step("lift", {"T": J(lift)}, lambda: robot.move_l(lift, speed=asp, accel=ac))
        if place is not None:
            ctx.step("place", {"T": J(place)}, lambda: robot.move_l(place, speed=sp, accel=ac))
            ctx.step("release", {}, lambda: grip.open())
        item = item_of(obj)
        item.update({"T_base_pin": J(T_pin), "T_base_tool_grasp": J(grasp), "held": held,
                     "placed": place is not None})
        if ctx.report is not None:
            ctx.report(item)
        self.finished = True
        return StepResult(True, items=[item])

    def done(self, ctx: TaskContext) -> bool:
        return self.finished
