"""GenTL camera through harvesters against the simulated producer shipped in the genicam wheel (viky.cti)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cam_helpers import capture_then_shutdown, started_camera

from cellctl.config import GenTLConfig
from cellctl.drivers import make_camera
from cellctl.errors import DeviceFault, DeviceUnavailable

pytest.importorskip("harvesters.core")
genicam = pytest.importorskip("genicam")
CTI = Path(genicam.__file__).parent / "viky.cti"
if not CTI.exists():
    pytest.skip(f"simulated GenTL producer not found at {CTI}", allow_module_level=True)

INTR = {"width": 400, "height": 400, "fx": 400.0, "fy": 400.0, "cx": 199.5, "cy": 199.5}


def _cam(**kw):
    return started_camera("vk", GenTLConfig(type="gentl", cti=str(CTI), **kw))


def test_multipart_range_and_intensity_become_points_and_color():
    """Viky's Range component is Coord3D A/B/C 32f in mm: A, B are the pixel's column and row, C the
    height of a bouncing ball (0 elsewhere, which is no measurement)."""
    frames, st = capture_then_shutdown(_cam(serial="1", components=["intensity", "range"]), 2)
    for f in frames:
        assert f.meta["pixel_formats"] == ["RGBa8", "Coord3D_A32f", "Coord3D_B32f", "Coord3D_C32f"]
        assert f.color.shape == (400, 400, 3) and f.color.dtype == np.uint8
        v, u = np.nonzero(f.depth > 0)
        assert len(f.points) == len(u) > 0
        np.testing.assert_allclose(f.points[:, 0], u * 0.001, atol=1e-7)      # mm -> m, row-major order
        np.testing.assert_allclose(f.points[:, 1], v * 0.001, atol=1e-7)
        np.testing.assert_allclose(f.points[:, 2], f.depth[v, u], atol=1e-7)
        assert f.intrinsics is None            # a flat grid is no pinhole projection: none are invented
        assert f.meta["too_many_invalid"]      # the ball covers a small part of the image
    assert st["serial"] == "1" and st["frames"] == 2 and st["frames_flagged_invalid"] == 2


def test_mono_image_as_depth_uses_the_configured_scale():
    (f,), _ = capture_then_shutdown(_cam(index=0, pixel_format="Mono8", depth_scale_m=0.002, intrinsics=INTR))
    raw = f.depth / 0.002
    np.testing.assert_allclose(raw, np.round(raw), atol=1e-3)                # whole raw values x scale
    assert raw.max() <= 255 + 1e-3 and f.meta["depth_from"] == "mono"
    assert len(f.points) == int((f.depth > 0).sum())
    assert f.intrinsics.to_json() == INTR


def test_bad_setups_fail_at_configure_with_a_clear_error(tmp_path):
    with pytest.raises(DeviceUnavailable, match="serials: 0, 1, 2"):
        _cam(serial="7")
    with pytest.raises(DeviceFault, match="not found"):
        make_camera("vk", GenTLConfig(type="gentl", cti=str(tmp_path / "none.cti"))).configure()
    with pytest.raises(DeviceFault, match="does not offer pixel format Mono16"):
        _cam(index=0, pixel_format="Mono16", intrinsics=INTR)
    with pytest.raises(DeviceFault, match="need intrinsics"):
        _cam(index=0, pixel_format="Mono8")


def test_a_plain_intensity_image_is_no_3d_frame():
    cam = _cam(index=2, pixel_format="Mono8", mono_as="intensity")
    try:
        with pytest.raises(DeviceFault, match="no range data"):
            cam.capture(timeout=5.0)
    finally:
        cam.shutdown()


def test_failed_reconfigure_leaves_the_camera_unconfigured():
    """configure() again after the device went away (here the config now names a serial the
    producer does not have) ends unconfigured: status says so and capture is refused as not
    active, instead of the driver claiming to stream with nothing open."""
    cam = _cam(index=0, pixel_format="Mono8", intrinsics=INTR)
    try:
        cam.capture(timeout=5.0)
        cam.cfg = cam.cfg.model_copy(update={"serial": "7"})
        with pytest.raises(DeviceUnavailable, match="no GenTL device"):
            cam.configure()
        assert cam.status()["state"] == "unconfigured"
        with pytest.raises(DeviceFault, match="not active"):
            cam.capture(timeout=1.0)
    finally:
        cam.shutdown()


def test_capture_returns_a_fresh_frame_not_a_queued_one():
    import time

    cam = _cam(index=0, pixel_format="Mono8", intrinsics=INTR, features={"AcquisitionFrameRate": 2.0})
    try:
        a = cam.capture(timeout=5.0).meta["frame_id"]
        time.sleep(2.6)                       # about 5 frames are produced meanwhile
        b = cam.capture(timeout=5.0).meta["frame_id"]
    finally:
        cam.shutdown()
    assert b - a >= 4                         # not the next queued frame (a + 1)


def test_no_frame_in_time_is_unavailable():
    cam = _cam(index=0, pixel_format="Mono8", intrinsics=INTR, features={"AcquisitionFrameRate": 1.0})
    try:
        cam.capture(timeout=5.0)
        with pytest.raises(DeviceUnavailable, match="no frame within"):
            cam.capture(timeout=0.2)          # the next frame is about 1 s away
        assert cam.status()["timeouts"] == 1
    finally:
        cam.shutdown()
