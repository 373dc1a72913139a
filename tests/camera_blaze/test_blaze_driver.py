"""BlazeCamera against the simulated blaze over GigE Vision on loopback."""
from __future__ import annotations

import time

import numpy as np
import pytest

from cellctl.config import BlazeAravisConfig, load_config
from cellctl.drivers.camera.blaze_aravis import BlazeCamera
from cellctl.drivers.sim.world import World
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Intrinsics


def _cfg(**kw) -> BlazeAravisConfig:
    kw.setdefault("timeout", 3.0)
    return BlazeAravisConfig(type="blaze_aravis", **kw)


def _truth(world_config):
    cfg = load_config(world_config)
    sc = cfg.sim.camera
    intr = Intrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy)
    world = World.from_config(cfg.sim.world)
    T = np.asarray(sc.T_base_camera)
    depth, _ = world.render_depth(T, intr)
    return world, T, intr, depth


@pytest.fixture
def cam(shared_fake):
    c = BlazeCamera("overhead", _cfg(serial="SIMT31", address="127.0.0.31"))
    c.configure()
    c.activate()
    yield c
    c.shutdown()


def test_depth_matches_world_to_the_millimetre(cam, world_config):
    _, _, intr, truth = _truth(world_config)
    f = cam.capture(timeout=5)
    assert f.camera_id == "overhead" and f.depth.dtype == np.float32
    assert f.intrinsics == intr
    both = (f.depth > 0) & (truth > 0)
    assert both.mean() > 0.99
    assert np.abs(f.depth[both] - truth[both]).max() < 0.001
    assert f.points.shape == (np.count_nonzero(f.depth), 3) and f.points.dtype == np.float32
    assert f.intensity.shape == f.depth.shape and f.confidence.shape == f.depth.shape


def test_top_layer_points_are_where_the_world_says(cam, world_config):
    world, T_base_camera, intr, _ = _truth(world_config)
    f = cam.capture(timeout=5)
    top_z = max(b.top_center()[2] for b in world.boxes)
    tops = [b for b in world.boxes if abs(b.top_center()[2] - top_z) < 1e-6]
    T_cam_base = np.linalg.inv(T_base_camera)
    for b in tops:
        c = b.top_center()
        p = T_cam_base[:3, :3] @ c + T_cam_base[:3, 3]
        u, v = intr.fx * p[0] / p[2] + intr.cx, intr.fy * p[1] / p[2] + intr.cy
        ui, vi = int(round(u)), int(round(v))
        z = f.depth[vi - 2:vi + 3, ui - 2:ui + 3]
        assert np.all(z > 0)
        x = (np.arange(ui - 2, ui + 3)[None, :] - intr.cx) * z / intr.fx
        y = (np.arange(vi - 2, vi + 3)[:, None] - intr.cy) * z / intr.fy
        pts_cam = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
        pts_base = pts_cam @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]
        assert np.allclose(pts_base[:, 2], top_z, atol=0.001)
        assert np.linalg.norm(pts_base.mean(axis=0)[:2] - c[:2]) < 0.01


def test_status_reports_stream_statistics(cam):
    cam.capture(timeout=5)
    s = cam.status()
    assert s["connected"] and s["serial"] == "SIMT31" and s["frames"] >= 1
    assert s["stream"]["n_completed_buffers"] >= 3
    assert "resend_requests" in s and "missing_packets" in s


def test_discovery_by_serial_without_address(shared_fake):
    c = BlazeCamera("d", _cfg(serial="SIMT31", components=["range"]))
    try:
        c.configure()
        assert c.status()["address"] == "127.0.0.31"
        assert c.capture(timeout=5).depth is not None
    finally:
        c.shutdown()


def test_unknown_serial_is_unavailable_quickly(shared_fake):
    c = BlazeCamera("x", _cfg(serial="NOSUCHCAM", timeout=2.0))
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match="NOSUCHCAM"):
        c.configure()
    assert time.monotonic() - t0 < 4.5


def test_second_controller_is_refused(cam):
    other = BlazeCamera("y", _cfg(address="127.0.0.31"))
    with pytest.raises(DeviceUnavailable, match="another application"):
        other.configure()


def test_wrong_serial_at_address_is_a_fault(shared_fake):
    c = BlazeCamera("x", _cfg(serial="OTHER", address="127.0.0.31"))
    with pytest.raises(DeviceFault, match="SIMT31"):
        c.configure()
