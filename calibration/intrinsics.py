"""Camera intrinsic calibration from the board images of a hand-eye dataset (cv2.calibrateCamera)."""
from __future__ import annotations

import cv2
import numpy as np

from cellctl.frame import Intrinsics

from .targets import Detection

MIN_VIEWS_K3 = 15          # fewer views: k3 held at 0 (too little of the image's edge seen to fit it)


def calibrate_intrinsics(detections: list[Detection], image_size: tuple[int, int], *,
                         min_corners: int = 8) -> tuple[Intrinsics, float]:
    """Intrinsics (pinhole + [k1, k2, p1, p2, k3]) from the detected corners of several views.

    image_size: (width, height) px. Views with fewer than ``min_corners`` corners are left out;
    k3 is held at 0 with fewer than 15 views. Returns (intrinsics, RMS reprojection error in px).
    Raises ValueError with fewer than 3 usable views.
    """
    views = [d for d in detections if d is not None and d.count >= min_corners]
    if len(views) < 3:
        raise ValueError(f"intrinsic calibration needs at least 3 views with >= {min_corners} corners, got {len(views)}")
    obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in views]
    img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in views]
    w, h = int(image_size[0]), int(image_size[1])
    K0 = cv2.initCameraMatrix2D(obj, img, (w, h), 1.0)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    if len(views) < MIN_VIEWS_K3:
        flags |= cv2.CALIB_FIX_K3
    rms, K, D, _r, _t = cv2.calibrateCamera(obj, img, (w, h), K0, np.zeros(5), flags=flags,
                                            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    D = np.ravel(D)[:5]
    return Intrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                      tuple(float(v) for v in D)), float(rms)
