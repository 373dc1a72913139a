"""Xtion driver over OpenNI2 against OpenNI2's Dummy device (320x240 depth in mm + RGB888 color, 30 fps)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cam_helpers import capture_then_shutdown, started_camera

from cellctl.config import XtionConfig
from cellctl.drivers import make_camera
from cellctl.errors import DeviceFault, DeviceUnavailable

openni2 = pytest.importorskip("openni.openni2", reason="PyPI openni package not installed")
LIB = "/usr/lib/x86_64-linux-gnu"
if not (Path(LIB) / "libOpenNI2.so.0").exists() and not (Path(LIB) / "libOpenNI2.so").exists():
    pytest.skip("libopenni2 is not installed", allow_module_level=True)


def _cam(**kw):
    return started_camera("xt", XtionConfig(type="xtion_openni2", uri="Dummy", **kw))


def test_dummy_device_streams_depth_in_metres_and_color():
    frames, st = capture_then_shutdown(_cam(), 3, timeout=2.0)
    for f in frames:
        assert f.depth.shape == (240, 320) and f.depth.dtype == np.float32
        mm = f.depth * 1000
        np.testing.assert_allclose(mm, np.round(mm), atol=1e-3)             # 1 mm depth units -> metres
        ok = f.depth > 0
        assert ok.any() and 0.5 < f.depth[ok].min() and f.depth.max() <= 2.0 + 1e-6
        assert len(f.points) == int(ok.sum())
        np.testing.assert_allclose(f.points[:, 2], f.depth[ok])
        assert f.color.shape == (240, 320, 3) and f.color.dtype == np.uint8
        assert f.meta["registered"] is False
    idx = [f.meta["frame_index"] for f in frames]
    assert idx == sorted(idx) and len(set(idx)) == 3                          # fresh frames
    assert st["registration"] == "unsupported"                               # Dummy cannot register
    assert st["frames"] == 3 and st["uri"] == "Dummy"


def test_intrinsics_from_field_of_view_or_config():
    (f,), _ = capture_then_shutdown(_cam(fov_deg=[60.0, 46.0], color=False), timeout=2.0)
    assert f.color is None
    assert abs(f.intrinsics.fx - 160 / math.tan(math.radians(30))) < 1e-9
    assert abs(f.intrinsics.fy - 120 / math.tan(math.radians(23))) < 1e-9
    override = {"width": 320, "height": 240, "fx": 300.0, "fy": 301.0, "cx": 160.0, "cy": 120.0}
    cam = _cam(intrinsics=override)
    try:
        assert cam.capture(timeout=2.0).intrinsics.to_json() == override
    finally:
        cam.shutdown()


def test_bad_setups_fail_clearly():
    with pytest.raises(DeviceUnavailable, match="NoSuchDevice"):
        make_camera("xt", XtionConfig(type="xtion_openni2", uri="NoSuchDevice")).configure()
    with pytest.raises(DeviceFault, match="640x480@30 not offered"):
        _cam(depth_mode=[640, 480, 30])
    with pytest.raises(DeviceFault, match="mirroring"):
        _cam(mirror=True)
    with pytest.raises(DeviceFault, match="intrinsics"):
        _cam(intrinsics={"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240})


def test_capture_before_activate_is_refused():
    cam = make_camera("xt", XtionConfig(type="xtion_openni2", uri="Dummy"))
    cam.configure()
    try:
        with pytest.raises(DeviceFault, match="not active"):
            cam.capture(timeout=1.0)
    finally:
        cam.shutdown()
