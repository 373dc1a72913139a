"""Overhead views of partial top layers: lower-layer tops seen only between the boxes standing on them."""
import numpy as np

from cellctl.vision.boxes import detect_boxes


def test_square_cartons_between_upper_boxes_bounded_by_their_feet(synth):
    # square cartons; the top layer is partial, and some lower tops are fixed only by the feet of
    # the upper boxes on the sides the camera sees
    sc = synth.make_scene(np.random.default_rng(207), kind="partial", view="top", size=(0.3, 0.3, 0.2))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    required = [g for g in sc.boxes if g.requested and g.visible >= 0.6]
    assert len(required) >= 8
    errs = []
    for g in required:
        e = min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for d in dets)
        errs.append(e)
    assert max(errs) < 0.02, np.round(errs, 4)
    # nothing else reported: every detection is on a box
    for d in dets:
        assert min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for g in sc.boxes) < 0.02


def test_thin_seams_split_two_to_one_cartons(synth):
    # 0.4 x 0.2 cartons, interlocked: two of them side by side have the outline of two turned
    # ones; only the 0-8 mm seams (single pixels seeing into the gap) tell the tilings apart
    sc = synth.make_scene(np.random.default_rng(307), kind="interlock", view="top", size=(0.4, 0.2, 0.2))
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    required = [g for g in sc.boxes if g.requested and g.visible >= 0.6]
    assert len(required) >= 8
    for g in required:
        assert min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for d in dets) < 0.01
    # no face laid across two cartons (those lie 0.1 m off any box centre)
    for d in dets:
        assert min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for g in sc.boxes) < 0.01


def test_square_cartons_in_the_window_between_two_upper_boxes(synth):
    # square cartons, partial top layer in a checkerboard: two lower tops are seen whole, each
    # between two upper boxes on opposite sides (one of them the far side, where the foot is
    # hidden) and bounded by the layer's free edge on a third side; they fill their window exactly
    sc = synth.make_scene(np.random.default_rng(151), kind="partial", view="top", camera="vga")
    assert sc.box_size[0] == sc.box_size[1]
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    required = [g for g in sc.boxes if g.requested and g.visible >= 0.6]
    assert len(required) == 8
    errs = [min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for d in dets) for g in required]
    assert max(errs) < 0.02, np.round(errs, 4)
    for d in dets:
        assert min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for g in sc.boxes) < 0.02


def _found_and_false(dets, sc, max_deg=10.0):
    """Required boxes found (centre within half the smaller footprint side and yaw within
    ``max_deg``, modulo 180) and detections matching no box that way (e.g. turned 90 deg)."""
    L, W, _ = sc.box_size
    thr = 0.5 * min(L, W)

    def yaw_err(d, g):
        a = np.degrees(np.arctan2(d.T[1, 0], d.T[0, 0]) - np.arctan2(g.T[1, 0], g.T[0, 0]))
        return abs((a + 90) % 180 - 90)

    def ok(d, g):
        return np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < thr and yaw_err(d, g) <= max_deg
    required = [g for g in sc.boxes if g.requested and g.visible >= 0.6]
    found = sum(any(ok(d, g) for d in dets) for g in required)
    false = sum(not any(ok(d, g) for g in sc.boxes if g.requested) for d in dets)
    return len(required), found, false


def test_a_top_across_a_seen_cut_of_the_other_orientation_is_not_placed(synth):
    # 0.35 x 0.25 cartons, interlocked, partial top layer: lower tops seen between the upper
    # boxes. A turned face laid over the free corner of the lower layer covers a carton and a
    # strip of its neighbour; the thin seam between them runs across the face's length one
    # width from its end, seen over part of the face only (half of its width), which the
    # crossed-seam test (over half the width) did not count. Without the cut test the scene has
    # one turned (false) box
    sc = synth.make_scene(np.random.default_rng(640), kind="partial", view="top", camera="vga")
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    req, found, false = _found_and_false(dets, sc)
    assert req == 7
    assert false == 0
    assert found >= 6


def test_lower_tops_along_a_free_edge_are_found_with_their_yaw(synth):
    # same class (scene 808 of the mixed sets, overhead): the first tiling laid a turned face
    # across the cut between two lower tops along the layer's free edge, and the cut is seen
    # over a third of the face; refused, the three tops of that column are found with their yaw
    # (before: 5 of 8 found, 2 turned). One turned face at the far corner, whose cut is not
    # seen, stays
    sc = synth.make_scene(np.random.default_rng(808), kind="partial", view="top")
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    req, found, false = _found_and_false(dets, sc)
    assert req == 8
    assert found >= 7
    assert false <= 1
