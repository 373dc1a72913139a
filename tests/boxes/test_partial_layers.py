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
