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
    c = BlazeCamera("overhead", _cfg(serial="SIMT31", address="127.0.0.31", confidence_threshold=300))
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


def test_discovery_by_user_id(shared_fake):
    c = BlazeCamera("u", _cfg(user_id="cellcam31", components=["range"]))
    try:
        c.configure()
        s = c.status()
        assert s["serial"] == "SIMT31" and s["address"] == "127.0.0.31"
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


def test_confidence_threshold_filters_weak_returns(shared_fake, world_config):
    _, _, _, truth = _truth(world_config)
    floor, box_tops = truth > 2.05, (truth > 0) & (truth < 1.5)
    c = BlazeCamera("c", _cfg(address="127.0.0.31", confidence_threshold=5000))
    try:
        c.configure()
        assert c.status()["features"]["ConfidenceThreshold"] == 5000
        f = c.capture(timeout=5)
    finally:
        c.shutdown()
    # the dark floor returns less light than the threshold, the cardboard tops more
    assert np.all(f.depth[floor] == 0)
    assert np.mean(f.depth[box_tops] > 0) > 0.99
    assert np.all(f.confidence[box_tops] >= 5000)


def test_driver_side_min_confidence(shared_fake, world_config):
    _, _, _, truth = _truth(world_config)
    c = BlazeCamera("c", _cfg(address="127.0.0.31", confidence_threshold=0, min_confidence=5000))
    try:
        c.configure()
        f = c.capture(timeout=5)
    finally:
        c.shutdown()
    assert np.all(f.depth[truth > 2.05] == 0)
    assert np.all((f.depth > 0) <= (f.confidence >= 5000))


def test_long_range_scale_and_offset(fake_blaze, shared_fake, world_config):
    """A second camera at once, with another C16 scale (LongRange) and a non-zero offset."""
    fake_blaze("127.0.0.34", "SIMT34", "--no-noise", "--c16-offset-mm", "500")
    _, _, _, truth = _truth(world_config)
    a = BlazeCamera("a", _cfg(serial="SIMT34", address="127.0.0.34", operating_mode="LongRange",
                              depth_max_mm=2000, frame_rate=5))
    b = BlazeCamera("b", _cfg(address="127.0.0.31", confidence_threshold=300, components=["range"]))
    try:
        a.configure()
        b.configure()
        assert a.status()["features"]["OperatingMode"] == "LongRange"
        assert a._scale_mm == 0.25 and a._offset_mm == 500
        fa, fb = a.capture(timeout=5), b.capture(timeout=5)
    finally:
        a.shutdown()
        b.shutdown()
    near = (truth > 0) & (truth <= 1.999)
    assert np.mean(fa.depth[near] > 0) > 0.99
    assert np.abs(fa.depth[near] - truth[near]).max() < 0.001
    assert np.all(fa.depth[truth > 2.001] == 0)          # beyond DepthMax
    assert fb.intensity is None and fb.depth is not None
    assert np.abs(fb.depth[near] - truth[near]).max() < 0.001


def test_camera_killed_and_restarted_reconnects(fake_blaze):
    fake = fake_blaze("127.0.0.32", "SIMT32", "--no-noise")
    c = BlazeCamera("r", _cfg(serial="SIMT32", address="127.0.0.32", components=["range"], timeout=2.0))
    try:
        c.configure()
        c.activate()
        assert c.capture(timeout=5).depth is not None
        fake.kill()
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable):
            c.capture(timeout=2.0)
        assert time.monotonic() - t0 < 8
        with pytest.raises(DeviceUnavailable, match="127.0.0.32"):
            c.capture(timeout=2.0)
        assert not c.status()["connected"]
        fake.start()
        f = c.capture(timeout=8.0)
        assert f.depth is not None and np.count_nonzero(f.depth) > 0
        s = c.status()
        assert s["connected"] and s["reconnects"] == 1
    finally:
        c.shutdown()


def test_camera_rebooted_between_captures_is_taken_again(fake_blaze):
    """A camera that restarts between two captures (a power blip) comes back with no controller.
    The heartbeat's verdict (read without a signal handler, see aravis_common.ControlWatch) makes
    the next capture report the lost control instead of timing out for ever, and the capture after
    that reconnects."""
    fake = fake_blaze("127.0.0.38", "SIMT38", "--no-noise")
    c = BlazeCamera("b", _cfg(serial="SIMT38", address="127.0.0.38", components=["range"], timeout=3.0))
    try:
        c.configure()
        c.activate()
        assert c.capture(timeout=5).depth is not None
        fake.kill()
        fake.start()
        errors, frame = [], None
        for _ in range(4):
            try:
                frame = c.capture(timeout=3.0)
                break
            except DeviceUnavailable as e:
                errors.append(str(e))
        assert frame is not None and np.count_nonzero(frame.depth) > 0, errors
        assert any("control connection lost" in e for e in errors), errors
        assert c.status()["reconnects"] == 1
    finally:
        c.shutdown()


def test_lost_packets_show_in_statistics(fake_blaze):
    fake_blaze("127.0.0.35", "SIMT35", "--no-noise", "--lost-packet-ratio", "0.01")
    c = BlazeCamera("l", _cfg(address="127.0.0.35", components=["range"], timeout=15.0))
    try:
        c.configure()
        for _ in range(10):
            f = c.capture(timeout=15.0)
            assert np.count_nonzero(f.depth) > 0.9 * f.depth.size     # only complete frames come out
            s = c.status()
            if s["frames"] >= 2 and s["incomplete_frames"] > 0:
                break
    finally:
        c.shutdown()
    # ~1 % of ~110 packets per frame are dropped by the fake: some frames were incomplete
    assert s["missing_packets"] > 0 and s["incomplete_frames"] > 0


def test_too_many_invalid_pixels_are_flagged(shared_fake):
    c = BlazeCamera("f", _cfg(address="127.0.0.31", confidence_threshold=300, depth_max_mm=1000,
                              max_invalid_fraction=0.5))
    try:
        c.configure()
        f = c.capture(timeout=5)
        s = c.status()
    finally:
        c.shutdown()
    assert np.count_nonzero(f.depth) == 0 and f.points.shape == (0, 3)
    assert f.meta["too_many_invalid"] and s["too_many_invalid"] and s["invalid_fraction"] == 1.0


STOCK_FAKE = """
import sys, time, gi
gi.require_version("Aravis", "0.8")
from gi.repository import Aravis
cam = Aravis.GvFakeCamera.new_full(sys.argv[1], "STOCK36", None)
print("READY" if cam.is_running() else "FAILED", flush=True)
time.sleep(60)
"""


def test_device_lacking_features_is_reported(world_config):
    import subprocess
    import sys

    from conftest import ensure_address, _aravis_ok

    if not _aravis_ok():
        pytest.skip("Aravis 0.8 GI bindings not available")
    ensure_address("127.0.0.36")
    p = subprocess.Popen([sys.executable, "-c", STOCK_FAKE, "127.0.0.36"], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "READY"
        c = BlazeCamera("s", _cfg(address="127.0.0.36", operating_mode="ShortRange", confidence_threshold=10))
        with pytest.raises(DeviceFault, match="OperatingMode.*ConfidenceThreshold|operating_mode"):
            c.configure()
        c = BlazeCamera("s", _cfg(address="127.0.0.36", components=["range"], trigger="free_run"))
        with pytest.raises(DeviceFault, match="Mono8 cannot be converted"):
            c.configure()
    finally:
        p.kill()
        p.wait(5)


def test_renders_the_live_world_from_the_world_server(fake_blaze, world_config):
    from cellctl.drivers.sim.world import WorldServer

    world, T_base_camera, intr, _ = _truth(world_config)
    srv = WorldServer(world).start()
    try:
        fake_blaze("127.0.0.37", "SIMT37", "--no-noise", "--world", f"127.0.0.1:{srv.address[1]}")
        c = BlazeCamera("w", _cfg(address="127.0.0.37", components=["range"]))
        c.configure()
        try:
            before = c.capture(timeout=5).depth
            top = max(world.boxes, key=lambda b: b.top_center()[2])
            with world._lock:
                world.boxes.remove(top)
                world.version += 1
            after = c.capture(timeout=5).depth
        finally:
            c.shutdown()
    finally:
        srv.close()
    p = np.linalg.inv(T_base_camera) @ np.append(top.top_center(), 1.0)
    u, v = int(round(intr.fx * p[0] / p[2] + intr.cx)), int(round(intr.fy * p[1] / p[2] + intr.cy))
    assert abs(before[v, u] - p[2]) < 0.001
    assert abs(after[v, u] - before[v, u] - top.size[2]) < 0.002   # now sees the box below


def test_eye_in_hand_camera_follows_the_tool(fake_blaze, world_config, tmp_path):
    from cellctl.drivers.sim.world import WorldServer
    from cellctl.geometry import make_T

    T_tool_camera = [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.05], [0.0, 0.0, 1.0, 0.02], [0.0, 0.0, 0.0, 1.0]]
    text = world_config.read_text() + f"    T_tool_camera: {T_tool_camera}\n"
    cfg_file = tmp_path / "eye_in_hand.yaml"
    cfg_file.write_text(text)
    world, _, intr, _ = _truth(world_config)
    down = np.diag([1.0, -1.0, -1.0])                         # tool z pointing down
    srv = WorldServer(world).start()
    try:
        fake_blaze("127.0.0.39", "SIMT39", "--no-noise", "--world", f"127.0.0.1:{srv.address[1]}", config=cfg_file)
        c = BlazeCamera("hand", _cfg(address="127.0.0.39", components=["range"]))
        c.configure()
        try:
            for xyz in ([0.75, 0.0, 0.9], [0.55, 0.2, 1.1]):
                T_base_tool = make_T(down, xyz)
                world.update_tool(T_base_tool, False)
                f = c.capture(timeout=5)
                truth, _ = world.render_depth(T_base_tool @ np.asarray(T_tool_camera), intr)
                both = (f.depth > 0) & (truth > 0)
                assert both.mean() > 0.99
                assert np.abs(f.depth[both] - truth[both]).max() < 0.001
        finally:
            c.shutdown()
    finally:
        srv.close()


@pytest.fixture(scope="module")
def multipart_fake(world_config):
    from conftest import FakeBlaze, _aravis_ok

    if not _aravis_ok():
        pytest.skip("Aravis 0.8 GI bindings not available")
    f = FakeBlaze("127.0.0.33", "SIMT33", world_config, ["--no-noise"]).start()
    yield f
    f.stop()


@pytest.mark.parametrize("trigger", ["software", "free_run"])
def test_multipart_frames(multipart_fake, world_config, trigger):
    _, _, _, truth = _truth(world_config)
    c = BlazeCamera("m", _cfg(address="127.0.0.33", multipart=True, trigger=trigger, packet_size=8000,
                              confidence_threshold=300, frame_rate=10))
    try:
        c.configure()
        assert c.status()["features"]["GevSCCFGMultiPartEnable"] is True
        f = c.capture(timeout=5)
        f2 = c.capture(timeout=5)
    finally:
        c.shutdown()
    assert f.meta["pixel_formats"] == {"range": "Coord3D_C16", "intensity": "Mono16", "confidence": "Confidence16"}
    both = (f.depth > 0) & (truth > 0)
    assert both.mean() > 0.99 and np.abs(f.depth[both] - truth[both]).max() < 0.001
    assert np.all(f.confidence[f.depth > 0] >= 300) and f.intensity.max() > 0
    assert f2.meta["frame_id"] > f.meta["frame_id"]
