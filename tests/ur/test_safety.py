"""cellctl.safety: workspace box, optional convex hull, tool cone, straight-path check."""
import numpy as np
import pytest

from cellctl.config import WorkspaceConfig
from cellctl.errors import MotionRefused
from cellctl.geometry import make_T
from cellctl.safety import check_segment, check_target

DOWN = np.diag([1.0, -1.0, -1.0])
WS = WorkspaceConfig(min=[-1, -1, -0.5], max=[1, 1, 1], tool_cone_deg=30.0, cone_axis=[0, 0, -1])


class HullWorkspace:
    """A workspace carrying a convex hull (a WorkspaceConfig with a ``hull`` field behaves alike)."""

    def __init__(self, base, hull):
        self.min, self.max = base.min, base.max
        self.tool_cone_deg, self.cone_axis = base.tool_cone_deg, base.cone_axis
        self.hull = hull


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_box_and_cone():
    check_target(make_T(DOWN, [0.5, 0, 0.2]), WS)
    with pytest.raises(MotionRefused, match="z=1.200 m outside"):
        check_target(make_T(DOWN, [0.5, 0, 1.2]), WS)
    check_target(make_T(DOWN @ Rx(np.radians(29)), [0.5, 0, 0.2]), WS)
    with pytest.raises(MotionRefused, match="31.0 deg"):
        check_target(make_T(DOWN @ Rx(np.radians(31)), [0.5, 0, 0.2]), WS)
    bad = make_T(DOWN, [0.5, 0, 0.2])
    bad[:3, :3] *= 1.1
    with pytest.raises(MotionRefused, match="proper rotation"):
        check_target(bad, WS)


def test_convex_hull_refuses_points_inside_the_box_but_outside_the_hull():
    # a wedge over the pallet side (x > 0) only
    hull = [[0.2, -0.8, -0.5], [0.9, -0.8, -0.5], [0.2, 0.8, -0.5], [0.9, 0.8, -0.5],
            [0.2, -0.8, 0.8], [0.9, -0.8, 0.8], [0.2, 0.8, 0.8], [0.9, 0.8, 0.8]]
    ws = HullWorkspace(WS, hull)
    check_target(make_T(DOWN, [0.5, 0.0, 0.2]), ws)
    with pytest.raises(MotionRefused, match="mm outside the workspace hull"):
        check_target(make_T(DOWN, [-0.5, 0.0, 0.2]), ws)
    with pytest.raises(MotionRefused, match="degenerate"):
        check_target(make_T(DOWN, [0.5, 0.0, 0.2]), HullWorkspace(WS, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]))


def test_segment_checks_points_along_the_way():
    a = make_T(DOWN @ Rx(np.radians(20)), [0.5, 0, 0.2])
    check_segment(a, make_T(DOWN, [0.6, 0.1, 0.3]), WS)
    # an end outside the box is refused by name
    with pytest.raises(MotionRefused, match="outside workspace"):
        check_segment(a, make_T(DOWN, [0.6, 0.1, 1.3]), WS)
    # a swing about the tool axis: refused exactly when a sampled orientation leaves the cone
    ws_narrow = WorkspaceConfig(min=WS.min, max=WS.max, tool_cone_deg=10.0, cone_axis=[0, 0, -1])
    start = make_T(DOWN @ Rx(np.radians(9)), [0.5, 0, 0.2])
    end = make_T(DOWN @ Rx(np.radians(9)) @ np.diag([-1.0, -1.0, 1.0]), [0.5, 0, 0.2])
    steps = np.linspace(0, 1, 11)[1:-1]
    from scipy.spatial.transform import Rotation, Slerp
    sl = Slerp([0, 1], Rotation.from_matrix(np.stack([start[:3, :3], end[:3, :3]])))
    outside = [f for f in steps if np.degrees(np.arccos(-sl([f]).as_matrix()[0][2, 2])) > 10.0]
    if outside:
        with pytest.raises(MotionRefused, match="path leaves"):
            check_segment(start, end, ws_narrow)
    else:
        check_segment(start, end, ws_narrow)
