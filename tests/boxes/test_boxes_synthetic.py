"""Box detection on ray-cast synthetic pallets with ToF-like noise (bench/synth_pallet.py)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes, detect_boxes_in_cloud


def match(dets, scene, thr=None):
    """Greedy centre matching -> (pairs (det, gt), unmatched detections)."""
    L, W, H = scene.box_size
    thr = thr or 0.5 * (min(W, H) if scene.view == "front" else min(L, W))
    pairs, used = [], set()
    free = []
    for d in dets:
        best = None
        for j, g in enumerate(scene.boxes):
            e = np.linalg.norm(d.T[:3, 3] - g.T[:3, 3])
            if j not in used and e < thr and (best is None or e < best[0]):
                best = (e, j)
        if best is None:
            free.append(d)
        else:
            used.add(best[1])
            pairs.append((d, scene.boxes[best[1]]))
    return pairs, free


def yaw_err_deg(d, g, square):
    z = d.T[:3, 2]
    xg = g.T[:3, 0] - (g.T[:3, 0] @ z) * z
    xg /= np.linalg.norm(xg)
    a = math.degrees(math.atan2(float(np.cross(xg, d.T[:3, 0]) @ z), float(xg @ d.T[:3, 0])))
    p = 90.0 if square else 180.0
    return abs((a + p / 2) % p - p / 2)


def check_scene(scene, dets, *, centre_mm=10.0, yaw_deg=2.0, tilt_deg=2.0):
    pairs, free = match(dets, scene)
    assert not free, f"{len(free)} detections match no box"
    assert all(g.requested for _, g in pairs), "a box of another size was reported"
    found = {id(g) for _, g in pairs}
    missing = [g for g in scene.boxes if g.requested and g.visible >= 0.6 and id(g) not in found]
    assert not missing, f"{len(missing)} required boxes not found"
    square = abs(scene.box_size[0] - scene.box_size[1]) < 1e-9
    for d, g in pairs:
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) * 1e3 < centre_mm
        assert math.degrees(math.acos(np.clip(d.T[:3, 2] @ g.T[:3, 2], -1, 1))) < tilt_deg
        assert yaw_err_deg(d, g, square) < yaw_deg
        assert np.allclose(d.size, scene.box_size)
        assert 0.0 <= d.score <= 1.0
        # right-handed box frame with z up
        assert np.linalg.det(d.T[:3, :3]) > 0.999 and d.T[2, 2] > 0.9
    return pairs


def test_touching_boxes_without_gaps_are_split_by_size(synth):
    rng = np.random.default_rng(11)
    sc = synth.make_scene(rng, kind="touching", size=(0.35, 0.25, 0.18))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    pairs = check_scene(sc, dets)
    assert len(pairs) >= 9


def test_interlocked_layers_square_footprint(synth):
    rng = np.random.default_rng(3)
    sc = synth.make_scene(rng, kind="interlock", size=(0.3, 0.3, 0.2))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    check_scene(sc, dets)


def test_a_layer_the_mixed_tiling_leaves_a_strip_in_is_tiled_in_one_orientation(synth):
    # a fully seen top layer of eight turned 0.4 x 0.3 cartons, few inner seams seen: the greedy
    # tiling put one length face among the width faces, left a 0.4 x 0.1 m strip unexplained and
    # refused the whole layer; tiled with width faces alone it is explained
    sc = synth.make_scene(np.random.default_rng(1376), kind="stray", view="top")
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    pairs = check_scene(sc, dets)
    assert len(pairs) >= 8


def test_partial_top_layer_reports_lower_layer_boxes(synth):
    rng = np.random.default_rng(5)
    sc = synth.make_scene(rng, kind="partial", size=(0.4, 0.3, 0.25))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    check_scene(sc, dets)
    # boxes of two layers are seen: the partial top layer and the lower one through its holes
    tops = {round(float(d.T[2, 3]), 2) for d in dets}
    assert len(tops) >= 2


def test_empty_pallet_gives_no_box(synth):
    rng = np.random.default_rng(2)
    sc = synth.make_scene(rng, kind="empty")
    assert detect_boxes(sc.depth, sc.intr, (0.4, 0.3, 0.25), T_base_camera=sc.T_base_camera) == []


def test_wrong_size_boxes_are_not_reported(synth):
    rng = np.random.default_rng(4)
    sc = synth.make_scene(rng, kind="stack", size=(0.6, 0.4, 0.3))
    # the pallet holds 0.6 x 0.4 cartons; ask for sizes that cannot tile their tops
    for wrong in ((0.45, 0.3, 0.3), (0.75, 0.4, 0.3), (0.5, 0.35, 0.3)):
        dets = detect_boxes(sc.depth, sc.intr, wrong, T_base_camera=sc.T_base_camera)
        assert dets == [], f"{len(dets)} boxes reported as {wrong}"
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    check_scene(sc, dets)


def test_without_base_frame_z_points_to_camera(synth):
    rng = np.random.default_rng(11)
    sc = synth.make_scene(rng, kind="touching", size=(0.35, 0.25, 0.18))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size)
    assert len(dets) >= 9
    for d in dets:
        # camera frame: box z towards the camera, i.e. against the viewing ray
        assert d.T[:3, 2] @ d.T[:3, 3] < 0
        assert d.frame == "camera"
    base = [sc.T_base_camera @ d.T for d in dets]
    ref = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    for Tb in base:
        e = min(np.linalg.norm(Tb[:3, 3] - r.T[:3, 3]) for r in ref)
        assert e < 0.005


def test_front_view_of_the_stack(synth):
    rng = np.random.default_rng(21)
    sc = synth.make_scene(rng, kind="touching", view="front", size=(0.4, 0.3, 0.25))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    pairs, free = match(dets, sc)
    assert not free and pairs
    front = [d for d, _ in pairs if d.face == "front"]
    assert front, "no box seen through its front face"
    for d, g in pairs:
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.008


def test_unorganized_cloud(synth):
    rng = np.random.default_rng(11)
    sc = synth.make_scene(rng, kind="touching", size=(0.35, 0.25, 0.18))
    from cellctl.frame import depth_to_points

    P = depth_to_points(sc.depth, sc.intr).astype(np.float64)
    rng.shuffle(P)
    Pb = P @ sc.T_base_camera[:3, :3].T + sc.T_base_camera[:3, 3]
    dets = detect_boxes_in_cloud(Pb, sc.box_size, T_base_cloud=np.eye(4))
    pairs, free = match(dets, sc)
    assert not free
    assert len(pairs) >= 8
    for d, g in pairs:
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.01


def test_bad_input_is_refused():
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    depth = np.ones((48, 64), np.float32)
    with pytest.raises(ValueError, match="L >= W"):
        detect_boxes(depth, intr, (0.2, 0.3, 0.1))
    with pytest.raises(ValueError, match="positive"):
        detect_boxes(depth, intr, (0.3, 0.2, 0.0))
    with pytest.raises(ValueError, match="intrinsics"):
        detect_boxes(np.ones((40, 64), np.float32), intr, (0.3, 0.2, 0.1))
    # a flat wall with no box edges: nothing
    assert detect_boxes(depth, intr, (0.3, 0.2, 0.1)) == []
