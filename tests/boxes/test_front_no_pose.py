"""Front views without a camera pose (--view front): "up" is found from the scene itself."""
import numpy as np
import pytest

from cellctl.vision.boxes import detect_boxes
from test_boxes_synthetic import match


def _front_view_found(synth, seed, **view):
    """Every required box of a generator front view found without a camera pose, none false, each
    within 1 cm and with z up (poses in the camera frame, compared in the base frame)."""
    rng = np.random.default_rng(seed)
    sc = synth.make_scene(rng, kind="stack", view="front")
    required = [b for b in sc.boxes if b.visible >= 0.6]
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, **view)         # camera frame
    for d in dets:
        d.T = sc.T_base_camera @ d.T
    pairs, free = match(dets, sc)
    assert not free
    assert len(pairs) >= len(required)
    for d, g in pairs:
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.01
        assert d.T[:3, 2] @ g.T[:3, 2] > np.cos(np.radians(2.0))      # z up, as the box's own z


@pytest.mark.parametrize("seed", [1, 3, 9])
def test_front_view_without_camera_pose(synth, seed):
    _front_view_found(synth, seed, view="front")


@pytest.mark.parametrize("seed", [1, 9])
def test_front_view_found_without_pose_or_view(synth, seed):
    """The contract's call without --cam-to-base and without --view: a camera in front of the
    stack, looking down at the floor before it, is recognised as a front view (it found no box and
    reported front faces as tops before)."""
    _front_view_found(synth, seed)


def test_overhead_view_without_pose_stays_overhead(synth):
    """An overhead view without a pose is still searched for tops only (its image is not mostly
    floor seen from the side): the same boxes as with the pose."""
    rng = np.random.default_rng(4)
    sc = synth.make_scene(rng, kind="stack", view="top")
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size)
    for d in dets:
        d.T = sc.T_base_camera @ d.T
    with_pose = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    assert len(dets) == len(with_pose) > 0
    for d in dets:
        assert min(np.linalg.norm(d.T[:3, 3] - e.T[:3, 3]) for e in with_pose) < 0.005
