"""The benchmark's board renderer is unbiased: detected ChArUco corners of a sharp, noise-free render
through a distorted camera sit on the true projections (no half-pixel or distortion-direction offset)."""
from __future__ import annotations

import cv2
import numpy as np

from cellctl.calibration.plan import board_views
from cellctl.calibration.synthetic import DEFAULT_BOARD
from cellctl.calibration.targets import Detector
from cellctl.drivers.sim.board import render_board_intensity
from cellctl.geometry import inv_T

from conftest import SMALL_INTR


def test_detected_corners_match_true_projections():
    det = Detector(DEFAULT_BOARD)
    K, D = SMALL_INTR.K(), np.asarray(SMALL_INTR.dist)
    offsets = []
    for V in board_views(4, DEFAULT_BOARD.center(), distance=(0.4, 0.55), max_tilt_deg=35, seed=7):
        T_cam_board = inv_T(V)
        img, _ = render_board_intensity(DEFAULT_BOARD.to_dict(), T_cam_board, np.eye(4), SMALL_INTR)
        d = det.detect(img)
        assert d is not None and d.count >= 30
        pr, _ = cv2.projectPoints(d.object_points, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3], K, D)
        offsets.append(d.image_points - pr.reshape(-1, 2))
    off = np.concatenate(offsets)
    # a convention mismatch would show as a common offset of up to 0.5 px
    assert np.all(np.abs(off.mean(axis=0)) < 0.01), off.mean(axis=0)
    assert np.sqrt(np.mean(np.sum(off ** 2, axis=1))) < 0.1
