"""Corner re-selection: a view whose corners are off (as a sub-pixel refinement locked onto marker
edges leaves them) gets re-refined corners that a rigid board explains; good corners stay."""
from __future__ import annotations

import cv2
import numpy as np

from cellctl.calibration.dataset import load_dataset
from cellctl.calibration.handeye import read_images
from cellctl.calibration.targets import Detection, Detector, reselect_corners


def _true_corners(truth, k, det):
    X, Y, Tbt = truth.X, truth.Y, truth.T_base_tool[k]
    T = np.linalg.inv(Tbt @ X) @ Y                      # eye-in-hand: T_camera_target
    intr = truth.intrinsics
    pr, _ = cv2.projectPoints(det.object_points.astype(np.float64), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3],
                              intr.K(), np.asarray(intr.dist))
    return pr.reshape(-1, 2)


def test_off_corners_are_refined_again_good_ones_kept(eih_dataset):
    d, truth = eih_dataset
    ds, images, _ = read_images(load_dataset(d))
    det = Detector(ds.board)
    dets = [det.detect(im) for im in images]
    rng = np.random.default_rng(0)
    off = list(dets)
    for i in (0, 3, 5):                                # 0.4 px off in random directions
        a = rng.uniform(0, 2 * np.pi, dets[i].count)
        off[i] = Detection(dets[i].ids, dets[i].image_points + 0.4 * np.c_[np.cos(a), np.sin(a)],
                           dets[i].object_points, dets[i].markers)
    got, chosen = reselect_corners(off, images, truth.intrinsics)
    for i, (g, d0) in enumerate(zip(got, dets)):
        if d0 is None:
            continue
        k = truth.names.index(ds.samples[i].name)
        e_before = np.sqrt(np.mean(np.sum((off[i].image_points - _true_corners(truth, k, d0)) ** 2, 1)))
        e_after = np.sqrt(np.mean(np.sum((g.image_points - _true_corners(truth, k, d0)) ** 2, 1)))
        if i in (0, 3, 5):
            assert chosen[i] > 0 and e_after < 0.15 < e_before, (i, e_before, e_after)
        else:
            assert e_after <= e_before + 0.01, (i, e_before, e_after)
