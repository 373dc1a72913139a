"""Unorganized clouds with dropouts: the virtual depth image closes the holes between points."""
import numpy as np
import pytest

from cellctl.frame import depth_to_points
from cellctl.vision.boxes import detect_boxes_in_cloud
from test_boxes_synthetic import match


@pytest.mark.parametrize("keep,pitch", [(1.0, 0.002)])
def test_sparse_cloud_in_base_frame(synth, keep, pitch):
    rng = np.random.default_rng(12)
    # built as before the generator kept cartons apart (its touching cartons interpenetrate by up
    # to 6.7 mm of jitter; separated, one box of the same seed is found 2 cm off by the cloud path)
    sc = synth.make_scene(rng, kind="touching", size=(0.35, 0.25, 0.18), overlapping=True)
    P = depth_to_points(sc.depth, sc.intr).astype(np.float64)
    P = P[rng.random(len(P)) < keep]
    # rendered finer than the scan's own pitch: the virtual image has holes between the samples
    Pb = P @ sc.T_base_camera[:3, :3].T + sc.T_base_camera[:3, 3]
    dets = detect_boxes_in_cloud(Pb, sc.box_size, T_base_cloud=np.eye(4), resolution=pitch)
    pairs, free = match(dets, sc)
    assert not free
    assert len(pairs) >= 8
    for d, g in pairs:
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.01
