"""Replay camera and `cellctl capture`: the capture layout round-trips, real exports replay correctly."""
from __future__ import annotations

import json

import numpy as np
import pytest
from cam_helpers import run_cli, shared, started_camera, synthetic_depth, write_yaml

from cellctl.config import ReplayConfig
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Intrinsics, depth_to_points
from cellctl.frameio import (depth_to_png_mm, fit_pinhole, read_extrinsics, write_extrinsics, write_intrinsics,
                             write_png)

INTR = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)
T_BC = [[0.0, -1.0, 0.0, 0.75], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.6], [0.0, 0.0, 0.0, 1.0]]


def _replay(path, **kw):
    return started_camera("rp", ReplayConfig(type="replay", path=str(path), **kw))


def _vendor_dir(tmp_path, n=3):
    """A directory as a vendor SDK exports it: depth PNGs (mm), IR pictures, one intrinsics file."""
    d = tmp_path / "export"
    d.mkdir()
    for i in range(n):
        write_png(d / f"shot{i:02d}_depth.png", depth_to_png_mm(synthetic_depth(seed=i)))
        write_png(d / f"shot{i:02d}_ir.png", (np.arange(64 * 48, dtype=np.uint32).reshape(48, 64) * (i + 1) % 65535)
                  .astype(np.uint16))
    write_intrinsics(d / "intrinsics.json", INTR)
    write_extrinsics(d / "extrinsics.json", np.array(T_BC))
    return d


def _frames(cam, n):
    return [cam.capture() for _ in range(n)]


def _assert_same(fa, fb):
    assert fa.intrinsics == fb.intrinsics
    np.testing.assert_array_equal(fa.depth, fb.depth)
    np.testing.assert_array_equal(fa.points, fb.points)
    for part in ("intensity", "color", "confidence"):
        a, b = getattr(fa, part), getattr(fb, part)
        assert (a is None) == (b is None), part
        if a is not None:
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fa.meta.get("T_base_camera"), fb.meta.get("T_base_camera"))


def test_vendor_export_replays_in_name_order_with_metres_and_extrinsics(tmp_path):
    d = _vendor_dir(tmp_path)
    cam = _replay(d, loop=False)
    frames = _frames(cam, 3)
    for i, f in enumerate(frames):
        want = synthetic_depth(seed=i)
        np.testing.assert_allclose(f.depth, want, atol=1e-6)          # mm PNG -> metres
        np.testing.assert_allclose(f.points, depth_to_points(want, INTR), atol=1e-6)
        assert f.intensity.dtype == np.uint16 and f.intensity.shape == (48, 64)
        assert f.meta["source"][0].startswith(f"shot{i:02d}")
        np.testing.assert_array_equal(f.meta["T_base_camera"], np.array(T_BC))
        assert f.camera_id == "rp"
    with pytest.raises(DeviceUnavailable, match="no more frames"):
        cam.capture()
    assert cam.status()["served"] == 3


def test_loop_wraps_to_the_first_frame(tmp_path):
    cam = _replay(_vendor_dir(tmp_path, n=2), loop=True)
    f0, _f1, f2 = _frames(cam, 3)
    np.testing.assert_array_equal(f0.depth, f2.depth)


def test_capture_of_a_replay_replays_identically(tmp_path, capsys):
    """capture(replay A) -> directory B; replay B gives the same frames as replay A."""
    a = _vendor_dir(tmp_path)
    cfg = write_yaml(tmp_path / "cell.yaml", f"cameras:\n  a:\n    type: replay\n    path: {a}\n    loop: false\n")
    b = tmp_path / "B"
    rc, doc, _err = run_cli(["capture", "--config", str(cfg), "--camera", "a", "--out", str(b), "--count", "3",
                             "--json"], capsys)
    assert rc == 0 and doc["ok"] and len(doc["frames"]) == 3
    assert (b / "000002_depth.png").exists() and (b / "000002.ply").exists() and (b / "000002_intensity.png").exists()
    assert json.loads((b / "intrinsics.json").read_text()) == INTR.to_json()
    np.testing.assert_array_equal(read_extrinsics(b / "extrinsics.json"), np.array(T_BC))
    for fa, fb in zip(_frames(_replay(a), 3), _frames(_replay(b), 3)):
        _assert_same(fa, fb)


def test_capture_writes_extrinsics_from_the_calibration(tmp_path, capsys):
    a = tmp_path / "a"
    a.mkdir()
    write_png(a / "000000_depth.png", depth_to_png_mm(synthetic_depth()))
    write_intrinsics(a / "intrinsics.json", INTR)
    T = [[1, 0, 0, 0.1], [0, -1, 0, 0.2], [0, 0, -1, 1.5], [0, 0, 0, 1]]
    cfg = write_yaml(tmp_path / "cell.yaml", f"cameras:\n  a: {{type: replay, path: {a}}}\n"
                     f"calibration:\n  - camera: a\n    fixed_T_base_camera: {json.dumps(T)}\n")
    rc, _doc, _err = run_cli(["capture", "--config", str(cfg), "--camera", "a", "--out", str(tmp_path / "o")], capsys)
    assert rc == 0
    np.testing.assert_array_equal(read_extrinsics(tmp_path / "o" / "extrinsics.json"), np.array(T, float))


@pytest.mark.parametrize("case", ["bad_yaml", "unknown_camera", "count0", "out_has_frames"])
def test_capture_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, case):
    a = _vendor_dir(tmp_path, n=1)
    good = f"cameras:\n  a:\n    type: replay\n    path: {a}\n"
    cfg = write_yaml(tmp_path / "cell.yaml", good + ("    bogus_key: 1\n" if case == "bad_yaml" else ""))
    out = tmp_path / "out"
    if case == "out_has_frames":
        out.mkdir()
        (out / "000000_depth.png").write_bytes(b"x")
    argv = ["capture", "--config", str(cfg), "--camera", "nope" if case == "unknown_camera" else "a",
            "--out", str(out), "--count", "0" if case == "count0" else "1", "--json"]
    rc, doc, err = run_cli(argv, capsys)
    assert rc == 2 and doc["ok"] is False and err
    if case == "out_has_frames":
        assert sorted(p.name for p in out.iterdir()) == ["000000_depth.png"]
    else:
        assert not out.exists()


def test_replay_refuses_depth_without_intrinsics_and_empty_dirs(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    with pytest.raises(DeviceFault, match="no frames"):
        _replay(d)
    write_png(d / "000000_depth.png", depth_to_png_mm(synthetic_depth()))
    with pytest.raises(DeviceFault, match="need intrinsics"):
        _replay(d)
    # an intrinsics override in the config is enough
    cam = _replay(d, intrinsics=INTR.to_json())
    assert len(cam.capture().points) == int((synthetic_depth() > 0).sum())


def test_invalid_fraction_is_flagged(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    depth = synthetic_depth()
    depth[:40] = 0
    write_png(d / "000000_depth.png", depth_to_png_mm(depth))
    write_intrinsics(d / "intrinsics.json", INTR)
    f = _replay(d, max_invalid_fraction=0.5).capture()
    assert f.meta["invalid_fraction"] > 0.8 and f.meta["too_many_invalid"]


def test_depth_png_mm_rounding_and_invalid():
    mm = depth_to_png_mm(np.array([[0.0, np.nan, 1.2344, 1.2346, 70.0, -1.0]], np.float32))
    assert mm.tolist() == [[0, 0, 1234, 1235, 0, 0]]


def test_fit_pinhole_recovers_intrinsics_and_rejects_non_pinhole_grids():
    d = synthetic_depth()
    v, u = np.indices(d.shape)
    xyz = np.stack([(u - INTR.cx) * d / INTR.fx, (v - INTR.cy) * d / INTR.fy, d], -1)
    xyz[d == 0] = np.nan
    got = fit_pinhole(xyz)
    assert got is not None
    assert abs(got.fx - INTR.fx) < 1e-3 and abs(got.fy - INTR.fy) < 1e-3
    assert abs(got.cx - INTR.cx) < 1e-3 and abs(got.cy - INTR.cy) < 1e-3
    grid = np.stack([u * 1.0, v * 1.0, 10 + np.sin(u)], -1)          # an x/y grid in mm, not a projection
    assert fit_pinhole(grid) is None


def test_real_rgbd_export_reproduces_the_published_box_cloud():
    """NEURA pallet capture: depth PNG + intrinsics + cam2root. The replayed points mapped with the
    export's extrinsics must reproduce the box cloud published with the data (root frame)."""
    from scipy.spatial import cKDTree

    from cellctl.vision.io import read_cloud

    d = shared("boxes-pallet-neura", "medium_box")
    f = _replay(d, extrinsics_file="cam2root.json", extrinsics_key="cam2root").capture()
    assert f.depth.shape == (480, 640) and f.color.shape == (480, 640, 3)
    assert 270_000 < len(f.points) < 290_000
    T = f.meta["T_base_camera"]
    p_root = f.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    box = read_cloud(d / "medium_box_0_raw.ply", units="m").points
    dist, _ = cKDTree(p_root).query(box)
    # most box points coincide exactly (the published cloud is the back-projected mask); the rest
    # lie within the depth quantum of their neighbours
    assert np.median(dist) < 1e-5 and (dist < 1e-5).mean() > 0.7 and np.percentile(dist, 99) < 3e-3


def test_real_organized_pcd_gives_depth_and_kinect_intrinsics():
    d = shared("pcl-data", "mOSD")
    f = _replay(d).capture()
    assert f.depth.shape == (480, 640)
    assert len(f.points) == 182292 == int((f.depth > 0).sum())
    # the organized grid is a pinhole projection: Kinect-like 525 px focal length, centred
    assert abs(f.intrinsics.fx - 525) < 1 and abs(f.intrinsics.cx - 319.5) < 1
    np.testing.assert_allclose(depth_to_points(f.depth, f.intrinsics), f.points, atol=2e-3)
