"""Pick planning for depalletizing: pick order, vacuum grasp poses and collision-free approaches."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cellctl.vision.boxes import BoxDetection


@dataclass
class PickPlan:
    """One box to pick, in the robot base frame (metres).

    ``T_base_tool``: vacuum grasp pose on the top-face centre, tool z pointing down into the box
    (tool z = -box z), tool x along the box length. ``T_approach`` / ``T_retreat``: the same
    orientation, above the grasp (approach along the top-face normal, retreat straight up along
    base z). ``ok`` False means refused, with ``reason``. ``order``: pick rank (0 first, -1 refused).
    ``layer``: 0 for the top layer, 1 below it, ...
    """

    box: BoxDetection
    T_base_tool: np.ndarray
    T_approach: np.ndarray
    T_retreat: np.ndarray
    ok: bool = True
    reason: str = ""
    order: int = -1
    layer: int = 0
    info: dict = field(default_factory=dict)


def _top_center(b: BoxDetection) -> np.ndarray:
    return b.T[:3, 3] + b.T[:3, 2] * (float(b.size[2]) / 2)


def _footprint(b: BoxDetection, grow: float = 0.0) -> np.ndarray:
    """4 x 2 corners of the box's footprint in base xy, grown by ``grow`` metres."""
    c = b.T[:2, 3]
    ex = b.T[:2, 0]
    ey = b.T[:2, 1]
    ex = ex / max(np.linalg.norm(ex), 1e-9)
    ey = ey / max(np.linalg.norm(ey), 1e-9)
    hl, hw = float(b.size[0]) / 2 + grow, float(b.size[1]) / 2 + grow
    return np.array([c + sx * hl * ex + sy * hw * ey for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def _overlap(P: np.ndarray, Q: np.ndarray) -> bool:
    """Convex polygons (N x 2) overlap with positive area (separating axis test)."""
    for poly in (P, Q):
        for i in range(len(poly)):
            e = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-e[1], e[0]])
            if np.linalg.norm(n) < 1e-12:
                continue
            a, b = P @ n, Q @ n
            if a.max() <= b.min() + 1e-9 or b.max() <= a.min() + 1e-9:
                return False
    return True


def _hull_distance(p: np.ndarray, pts: np.ndarray) -> float:
    """Distance (m) from p to the boundary of the convex hull of pts (0 when hull is degenerate)."""
    if len(pts) < 3:
        return 0.0
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return 0.0
    d = np.inf
    for eq in hull.equations:
        d = min(d, abs(float(eq[:2] @ p + eq[2])))
    return float(d)


def grasp_pose(b: BoxDetection) -> np.ndarray:
    """Vacuum grasp T_base_tool on the top-face centre: tool z = -box z, tool x = box x."""
    T = np.eye(4)
    z = -b.T[:3, 2] / np.linalg.norm(b.T[:3, 2])
    x = b.T[:3, 0] - (b.T[:3, 0] @ z) * z
    x /= np.linalg.norm(x)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = _top_center(b)
    return T


def plan_picks(boxes_base: list[BoxDetection], *, approach_height: float = 0.15,
               retreat_height: float | None = None, clearance: float = 0.01, layer_tol: float = 0.03,
               max_tilt_deg: float = 20.0, reach: tuple[float, float] | None = None,
               robot_xy=(0.0, 0.0)) -> list[PickPlan]:
    """Order boxes (base frame, z up) for picking and plan a vacuum grasp for each.

    Top layer first (tops within ``layer_tol`` metres form one layer); inside a layer the boxes
    on the outer edge of the layer first, then the nearest to the robot (``robot_xy``). A box is
    refused (``ok`` False, with ``reason``) when another box whose top is higher than its own
    (+ ``clearance``) overlaps its footprint grown by ``clearance`` (the vacuum tool would hit it
    on the way down), when its top is tilted more than ``max_tilt_deg`` from base z, or when
    ``reach`` = (min_radius, max_radius) metres from ``robot_xy`` excludes it. ``approach_height``
    and ``retreat_height`` (default = approach) are metres above the grasp.
    Returns the accepted plans in pick order, then the refused ones.
    """
    if approach_height <= 0:
        raise ValueError("approach_height must be positive (m)")
    retreat = approach_height if retreat_height is None else float(retreat_height)
    if retreat <= 0:
        raise ValueError("retreat_height must be positive (m)")
    boxes = list(boxes_base)
    if not boxes:
        return []
    tops = np.array([_top_center(b)[2] for b in boxes])
    # layers: cluster top heights from the highest down
    order_h = np.argsort(-tops)
    layer = np.zeros(len(boxes), int)
    cur, ref = 0, tops[order_h[0]]
    for i in order_h:
        if ref - tops[i] > layer_tol:
            cur += 1
            ref = tops[i]
        layer[i] = cur
    plans = []
    robot = np.asarray(robot_xy, float)
    for i, b in enumerate(boxes):
        Tg = grasp_pose(b)
        up_box = b.T[:3, 2] / np.linalg.norm(b.T[:3, 2])
        Ta = Tg.copy()
        Ta[:3, 3] = Tg[:3, 3] + up_box * approach_height
        Tr = Tg.copy()
        Tr[:3, 3] = Tg[:3, 3] + np.array([0.0, 0.0, retreat])
        p = PickPlan(box=b, T_base_tool=Tg, T_approach=Ta, T_retreat=Tr, layer=int(layer[i]))
        tilt = math.degrees(math.acos(float(np.clip(up_box[2], -1, 1))))
        p.info["tilt_deg"] = tilt
        if tilt > max_tilt_deg:
            p.ok, p.reason = False, f"top face tilted {tilt:.1f} deg > {max_tilt_deg:.1f} deg"
        r = float(np.linalg.norm(Tg[:2, 3] - robot))
        p.info["radius"] = r
        if p.ok and reach is not None and not (reach[0] <= r <= reach[1]):
            p.ok, p.reason = False, f"out of reach: {r:.3f} m from the robot, allowed {reach[0]:.3f}..{reach[1]:.3f} m"
        if p.ok:
            fp = _footprint(b, clearance)
            for j, o in enumerate(boxes):
                if j == i or tops[j] <= tops[i] + clearance:
                    continue
                if _overlap(fp, _footprint(o)):
                    c = o.T[:3, 3]
                    p.ok = False
                    p.reason = (f"approach blocked by a higher box at [{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}] "
                                f"(top {tops[j] - tops[i]:.3f} m above)")
                    break
        plans.append(p)
    # order: layer, then outer edge of the layer, then nearest to the robot
    keys = []
    for i, p in enumerate(plans):
        same = np.array([_top_center(q.box)[:2] for q in plans if q.layer == p.layer])
        edge = _hull_distance(_top_center(p.box)[:2], same)
        p.info["edge_distance"] = edge
        keys.append((p.layer, round(edge / 0.05), p.info["radius"]))
    idx = sorted(range(len(plans)), key=lambda k: keys[k])
    ok = [plans[k] for k in idx if plans[k].ok]
    bad = [plans[k] for k in idx if not plans[k].ok]
    for n, p in enumerate(ok):
        p.order = n
    return ok + bad
