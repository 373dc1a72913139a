"""Pure unit tests of BlazeCamera's conversions (no device)."""
from __future__ import annotations

import numpy as np


def test_driver_points_equal_frame_depth_to_points():
    from cellctl.config import BlazeAravisConfig
    from cellctl.drivers.camera.blaze_aravis import BlazeCamera
    from cellctl.frame import Intrinsics, depth_to_points

    c = BlazeCamera("p", BlazeAravisConfig(type="blaze_aravis", address="192.0.2.1"))
    c._intr = Intrinsics(64, 48, 50.0, 52.0, 31.0, 24.5)
    d = np.random.default_rng(0).uniform(0.5, 3, (48, 64)).astype(np.float32)
    d[::3, ::5] = 0
    assert np.allclose(c._points(d), depth_to_points(d, c._intr), atol=1e-6)


def test_c16_scaling_offset_and_invalid_value():
    from cellctl.config import BlazeAravisConfig
    from cellctl.drivers.camera.blaze_aravis import BlazeCamera
    from cellctl.frame import Intrinsics

    c = BlazeCamera("p", BlazeAravisConfig(type="blaze_aravis", address="192.0.2.1", min_confidence=100))
    c._intr = Intrinsics(4, 1, 10.0, 10.0, 1.5, 0.0)
    c._scale_mm, c._offset_mm, c._invalid_value = 0.25, 500.0, 0.0
    raw = np.array([[0, 4000, 8000, 8000]], np.uint16)
    conf = np.array([[900, 900, 900, 50]], np.uint16)
    f = c._to_frame({"range": (raw, 0x011000B8, 10**18, 7), "confidence": (conf, 0x011000C7, 10**18, 8)})
    assert np.allclose(f.depth, [[0.0, 1.5, 2.5, 0.0]])          # 4000 * 0.25 mm + 500 mm = 1.5 m
    assert f.points.shape == (2, 3) and f.meta["invalid_fraction"] == 0.5 and f.stamp == 1e9
