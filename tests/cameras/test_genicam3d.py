"""GenICam 3D camera over Aravis against the simulated structured-light camera (GigE Vision on loopback)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from cam_helpers import FakeProcess, capture_then_shutdown, loopback_address, run_cli, started_camera, write_yaml

from cellctl.config import GenICam3DConfig, ReplayConfig
from cellctl.drivers import make_camera
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Intrinsics, depth_to_points

pytest.importorskip("gi")

W, H, FX = 160, 120, 140.0
C16_SCALE_MM, C16_OFFSET_MM = 0.1, 500.0
HOST_MAIN, HOST_VANISH, HOST_SLOW, HOST_TOF, HOST_SWAP = "127.0.0.50", "127.0.0.51", "127.0.0.52", "127.0.0.53", "127.0.0.54"
HOST_ABSENT = "127.0.0.69"


def _fake_argv(host, serial, truth):
    return ["-m", "cellctl.drivers.sim.sl_camera", "--host", host, "--serial", serial, "--width", str(W),
            "--height", str(H), "--fx", str(FX), "--max-depth-m", "2.0", "--c16-scale-mm", str(C16_SCALE_MM),
            "--c16-offset-mm", str(C16_OFFSET_MM), "--frame-rate", "20", "--truth-out", str(truth),
            "--user-id", f"cell-{serial}"]


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    host = loopback_address(HOST_MAIN)
    truth = tmp_path_factory.mktemp("sl") / "truth.npy"
    fp = FakeProcess(_fake_argv(host, "SL50", truth))
    fp.truth = np.load(truth)
    fp.intr = Intrinsics.from_json(fp.info["intrinsics"])
    yield fp
    fp.stop()


def _cam(**kw):
    return started_camera("sl", GenICam3DConfig(type="genicam3d_aravis", **kw))


def test_point_cloud_matches_the_rendered_world(fake):
    (f,), _ = capture_then_shutdown(_cam(address=HOST_MAIN, pixel_format="Coord3D_ABC32f"))
    truth = fake.truth
    assert f.intrinsics == fake.intr                                   # from Scan3dFocalLength / PrincipalPoint
    np.testing.assert_allclose(f.depth, truth, atol=1e-6)
    assert len(f.points) == int((truth > 0).sum())
    np.testing.assert_allclose(f.points, depth_to_points(truth, fake.intr), atol=1e-5)   # 0.01 mm
    assert abs(f.meta["invalid_fraction"] - float((truth == 0).mean())) < 1e-9
    assert f.camera_id == "sl" and abs(f.stamp - time.time()) < 10


def test_depth_map_scaling_is_right_to_a_tenth_of_a_millimetre(fake):
    """Coord3D_C16 with Scan3dCoordinateScale 0.1 mm and Offset 500 mm, found by serial (discovery)."""
    (f,), st = capture_then_shutdown(_cam(serial="SL50", pixel_format="Coord3D_C16"))
    ok = fake.truth > 0
    np.testing.assert_array_equal(f.depth > 0, ok)
    assert np.abs(f.depth[ok] - fake.truth[ok]).max() <= C16_SCALE_MM / 2 / 1000 + 1e-6
    assert st["serial"] == "SL50" and st["frames"] == 1 and st["intrinsics_source"] == "device"


def test_too_many_invalid_pixels_are_flagged(fake):
    cam = _cam(address=HOST_MAIN, pixel_format="Coord3D_C32f", max_invalid_fraction=0.2)
    try:
        f = cam.capture(timeout=5.0)
        assert f.meta["too_many_invalid"] and cam.status()["frames_flagged_invalid"] == 1
    finally:
        cam.shutdown()


def test_wrong_identity_and_bad_intrinsics_fail_at_configure(fake):
    with pytest.raises(DeviceFault, match="serial"):
        _cam(address=HOST_MAIN, serial="OTHER")
    with pytest.raises(DeviceFault, match="intrinsics"):
        _cam(address=HOST_MAIN, intrinsics={"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240})
    with pytest.raises(DeviceFault, match="no feature"):
        _cam(address=HOST_MAIN, features={"NoSuchFeature": 3})
    with pytest.raises(DeviceFault, match="multipart"):
        _cam(address=HOST_MAIN, multipart=True)
    with pytest.raises(DeviceFault, match="ComponentSelector"):
        _cam(address=HOST_MAIN, components=["range", "intensity"])


def test_found_by_serial_and_user_id(fake):
    cam = _cam(serial="SL50", user_id="cell-SL50", pixel_format="Coord3D_C32f")
    try:
        assert len(cam.capture(timeout=5.0).points) == int((fake.truth > 0).sum())
    finally:
        cam.shutdown()
    with pytest.raises(DeviceUnavailable, match="user id"):
        _cam(serial="SL50", user_id="someone-else")


def test_features_from_the_config_are_written(fake):
    cam = _cam(address=HOST_MAIN, features={"AcquisitionFrameRate": 5.0, "ExposureTime": 3000})
    try:
        stamps = [cam.capture(timeout=5.0).stamp for _ in range(5)]
    finally:
        cam.shutdown()
    # 5 frames/s now (0.2 s apart), the fake's 20 frames/s (0.05 s) before
    assert np.median(np.diff(stamps)) > 0.15


def test_no_frame_within_the_timeout_says_so(tmp_path):
    """A camera that sends no frame in time (1 frame/s, 0.3 s timeout) gives DeviceUnavailable
    saying that no frame came within the timeout, not that the camera stopped answering."""
    host = loopback_address(HOST_SLOW)
    argv = _fake_argv(host, "SL52", tmp_path / "t.npy")
    argv[argv.index("--frame-rate") + 1] = "1"
    fp = FakeProcess(argv)
    cam = make_camera("sl", GenICam3DConfig(type="genicam3d_aravis", address=host))
    try:
        cam.configure()
        cam.activate()
        for _ in range(2):                            # the second frame is on the fake's 1 s beat
            cam.capture(timeout=5.0)                  # just after a frame: the next is 1 s away
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable, match=r"no complete frame within 0\.3 s"):
            cam.capture(timeout=0.3)
        assert time.monotonic() - t0 < 5.0              # ends at the timeout, however loaded the machine
        assert cam.status()["timeouts"] == 1
    finally:
        cam.shutdown()
        fp.stop()


def test_absent_camera_is_unavailable_naming_the_address():
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match=HOST_ABSENT.replace(".", r"\.")):
        _cam(address=HOST_ABSENT)
    assert time.monotonic() - t0 < 6.0


def test_capture_command_then_replay_gives_the_same_cloud(fake, tmp_path, capsys):
    cfg = write_yaml(tmp_path / "cell.yaml", f"cameras:\n  sl:\n    type: genicam3d_aravis\n"
                     f"    address: {HOST_MAIN}\n    pixel_format: Coord3D_ABC32f\n")
    out = tmp_path / "cap"
    rc, doc, _ = run_cli(["capture", "--config", str(cfg), "--camera", "sl", "--out", str(out), "--count", "2",
                          "--json"], capsys)
    assert rc == 0 and doc["ok"] and doc["intrinsics"] == fake.intr.to_json()
    rp = make_camera("rp", ReplayConfig(type="replay", path=str(out)))
    rp.configure()
    rp.activate()
    f = rp.capture()
    np.testing.assert_allclose(f.points, depth_to_points(fake.truth, fake.intr), atol=1e-5)
    np.testing.assert_allclose(f.depth, fake.truth, atol=0.0005)           # PNG keeps whole millimetres


def test_camera_vanishing_mid_stream_then_coming_back(tmp_path):
    host = loopback_address(HOST_VANISH)
    truth = tmp_path / "t.npy"
    fp = FakeProcess(_fake_argv(host, "SL51", truth))
    cam = make_camera("sl", GenICam3DConfig(type="genicam3d_aravis", address=host, serial="SL51"))
    try:
        cam.configure()
        cam.activate()
        assert len(cam.capture(timeout=5.0).points) > 0
        fp.stop()
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable, match=host.replace(".", r"\.")):
            cam.capture(timeout=1.5)
        assert time.monotonic() - t0 < 4.0
        fp = FakeProcess(_fake_argv(host, "SL51", truth))
        f = cam.capture(timeout=5.0)                   # reconnects, then streams again
        assert len(f.points) == int((np.load(truth) > 0).sum())
        assert cam.status()["reconnects"] >= 1
    finally:
        cam.shutdown()
        fp.stop()


def test_failed_reconnect_releases_the_camera(tmp_path):
    """When the camera at the address comes back as another one (serial mismatch), the reconnect
    fails with DeviceFault and lets the camera go, so that another client can open it."""
    host = loopback_address(HOST_SWAP)
    fp = FakeProcess(_fake_argv(host, "SL54", tmp_path / "a.npy"))
    cam = make_camera("sl", GenICam3DConfig(type="genicam3d_aravis", address=host, serial="SL54"))
    other = None
    try:
        cam.configure()
        cam.activate()
        cam.capture(timeout=5.0)
        fp.stop()
        with pytest.raises(DeviceUnavailable):
            cam.capture(timeout=1.5)
        fp = FakeProcess(_fake_argv(host, "SL55", tmp_path / "b.npy"))
        with pytest.raises(DeviceFault, match="serial"):
            cam.capture(timeout=5.0)
        other = started_camera("sl2", GenICam3DConfig(type="genicam3d_aravis", address=host, serial="SL55"))
        assert len(other.capture(timeout=5.0).points) > 0
    finally:
        if other is not None:
            other.shutdown()
        cam.shutdown()
        fp.stop()


def test_multipart_range_intensity_confidence_from_the_blaze_simulator():
    """The project's simulated blaze sends GigE Vision multipart (Coord3D_C16 + Mono16 + Confidence16):
    the generic driver selects the components, switches multipart on and gets the world's depth."""
    pytest.importorskip("cellctl.drivers.sim.tof_camera")
    from cellctl.config import load_config
    from cellctl.drivers.sim.world import World

    host = loopback_address(HOST_TOF)
    fp = FakeProcess(["-m", "cellctl.drivers.sim.tof_camera", "--host", host, "--serial", "SLTOF53", "--no-noise"],
                     ready_marker="READY")
    cam = make_camera("tof", GenICam3DConfig(type="genicam3d_aravis", address=host, pixel_format="Coord3D_C16",
                                             multipart=True, components=["range", "intensity", "confidence"],
                                             features={"TriggerMode": "Off"}))
    try:
        cam.configure()
        cam.activate()
        f = cam.capture(timeout=5.0)
    finally:
        cam.shutdown()
        fp.stop()
    assert f.meta["pixel_formats"] == ["Coord3D_C16", "Mono16", "Confidence16"]
    assert f.intensity.shape == f.confidence.shape == f.depth.shape
    sc = load_config().sim.camera
    intr = Intrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy)
    assert f.intrinsics == intr
    truth, _ = World.from_config(load_config().sim.world).render_depth(np.array(sc.T_base_camera), intr)
    ok = truth > 0
    np.testing.assert_array_equal(f.depth > 0, ok)
    assert np.abs(f.depth[ok] - truth[ok]).max() < 0.0001        # Coord3D_C16 scaled to within 0.1 mm
