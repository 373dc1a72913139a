"""Pick planning: top layer first, grasp poses on the top-face centre, blocked approaches refused."""
import numpy as np
import pytest

from cellctl.vision.boxes import BoxDetection, detect_boxes
from cellctl.vision.pickplan import plan_picks


def box(x, y, z_top, size=(0.4, 0.3, 0.25), yaw=0.0):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z_top - size[2] / 2]
    return BoxDetection(T=T, size=np.array(size), score=0.9, frame="base")


def test_top_layer_first_and_grasp_pose():
    boxes = [box(0.0, 0.0, 0.5), box(0.5, 0.0, 0.75), box(0.5, 0.35, 0.75, yaw=np.pi / 2)]
    plans = plan_picks(boxes, approach_height=0.2)
    ok = [p for p in plans if p.ok]
    assert [p.layer for p in ok][:2] == [0, 0]
    assert ok[0].box.T[2, 3] > boxes[0].T[2, 3]
    for p in ok:
        Tg = p.T_base_tool
        assert np.allclose(Tg[:3, 2], -p.box.T[:3, 2])          # tool z down into the box
        assert np.allclose(Tg[:3, 0], p.box.T[:3, 0])           # tool x along the length
        assert np.isclose(Tg[2, 3], p.box.T[2, 3] + p.box.size[2] / 2)
        assert np.allclose(p.T_approach[:3, 3], Tg[:3, 3] + [0, 0, 0.2])
        assert np.allclose(p.T_approach[:3, :3], Tg[:3, :3])
        assert np.linalg.det(Tg[:3, :3]) > 0.999
    assert [p.order for p in ok] == list(range(len(ok)))


def test_box_under_a_higher_neighbour_is_refused():
    low = box(0.0, 0.0, 0.5)
    # a box one layer up that overlaps the low box's footprint by 5 cm
    high = box(0.35, 0.0, 0.75)
    plans = plan_picks([low, high], approach_height=0.15)
    by = {id(p.box): p for p in plans}
    assert by[id(high)].ok
    assert not by[id(low)].ok and "higher box" in by[id(low)].reason
    # side by side at different heights without overlap: both pickable, the higher first
    plans = plan_picks([box(0.0, 0.0, 0.5), box(0.45, 0.0, 0.75)], approach_height=0.15)
    assert all(p.ok for p in plans) and plans[0].box.T[2, 3] > plans[1].box.T[2, 3]


def test_refusals_tilt_and_reach():
    tilted = box(0.0, 0.0, 0.5)
    a = np.radians(30)
    tilted.T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    far = box(3.0, 0.0, 0.5)
    plans = plan_picks([tilted, far], approach_height=0.1, reach=(0.2, 1.5))
    assert not any(p.ok for p in plans)
    reasons = " ".join(p.reason for p in plans)
    assert "tilted" in reasons and "out of reach" in reasons
    with pytest.raises(ValueError):
        plan_picks([far], approach_height=0.0)
    assert plan_picks([], approach_height=0.1) == []


def test_plan_on_detections(synth):
    sc = synth.make_scene(np.random.default_rng(5), kind="partial", size=(0.4, 0.3, 0.25))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    plans = plan_picks(dets, approach_height=0.15)
    ok = [p for p in plans if p.ok]
    assert ok
    top = max(d.T[2, 3] for d in dets)
    assert abs(ok[0].box.T[2, 3] - top) < 0.03
    # every refused box lies under a higher detected box
    for p in plans:
        if not p.ok:
            assert "higher box" in p.reason
