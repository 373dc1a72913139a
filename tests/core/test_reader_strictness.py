"""The library readers (used by the daemon's tasks and drivers, not only by the CLI) refuse bad
files with a clear error, and take transforms written with few decimals by other tools."""
import json
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.config import ConfigError, load_config
from cellctl.frame import Intrinsics
from cellctl.frameio import FrameIOError, read_extrinsics, read_intrinsics
from cellctl.geometry import T_from_json
from cellctl.vision import io as vio

GOOD = {"width": 640, "height": 480, "fx": 520.0, "fy": 521.0, "cx": 319.5, "cy": 239.5}


def _rounded(decimals: int, seed: int = 0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.round(Rotation.from_euler("xyz", [148.3, -56.3, 82.1 + seed], degrees=True).as_matrix(), decimals)
    T[:3, 3] = [0.75, -0.1, 1.6]
    return T


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_truncated_ply_is_refused_by_the_library_reader(tmp_path, kind):
    pts = np.random.default_rng(0).normal(size=(6000, 3))
    p = tmp_path / "scene.ply"
    vio.write_cloud(p, pts, ascii=(kind == "ascii"))
    assert len(vio.read_cloud(p, units="m").points) == 6000
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 3])
    with pytest.raises(vio.CloudIOError, match="truncated"):
        vio.read_cloud(p, units="m")
    with pytest.raises(vio.CloudIOError, match="truncated"):
        vio.read_model(p, units="m")


@pytest.mark.parametrize("bad, word", [
    ({"width": 160.7}, "whole number"), ({"width": True}, "whole number"), ({"height": "480"}, "whole number"),
    ({"dist": [0.1, 0.0, 0.0]}, "dist"), ({"dist": 0.1}, "dist"), ({"dist": [float("nan")] * 5}, "dist"),
    ({"cx": 1e12}, "principal point"), ({"fx": float("nan")}, "finite"), ({"fy": 0}, "positive"),
])
def test_intrinsics_no_camera_has_are_refused_everywhere(tmp_path, bad, word):
    d = {**GOOD, **bad}
    with pytest.raises(ValueError, match=word):
        Intrinsics.from_json(d)
    # the replay camera's intrinsics.json ...
    f = tmp_path / "intrinsics.json"
    f.write_text(json.dumps(d))
    with pytest.raises(FrameIOError, match=word):
        read_intrinsics(f)
    # ... and a config's override: refused before any device is touched
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(textwrap.dedent(f"""
        cameras:
          c: {{type: replay, path: ., intrinsics: {json.dumps(d).replace('NaN', '.nan')}}}
        """))
    with pytest.raises(ConfigError) as ei:
        load_config(cfg)
    assert "cameras.c" in ei.value.messages[0]


def test_good_intrinsics_round_trip():
    d = {**GOOD, "dist": [-0.12, 0.09, 0.0, 0.0, -0.02]}
    assert Intrinsics.from_json(d).to_json() == d
    assert Intrinsics.from_json({**GOOD, "width": 640.0}).width == 640


def test_transform_written_with_four_decimals_is_taken_as_the_nearest_rotation(tmp_path, caplog):
    T4 = _rounded(4)
    assert np.abs(T4[:3, :3].T @ T4[:3, :3] - np.eye(3)).max() > 1e-4      # beyond the strict tolerance
    with pytest.raises(ValueError, match="rotation"):
        T_from_json(T4)                                                      # motion targets stay strict
    T = T_from_json(T4, rounded=True, where="cam")
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    assert np.abs(R - T4[:3, :3]).max() < 2e-4                               # the same rotation, to the rounding
    assert np.array_equal(T[:3, 3], T4[:3, 3]) and "nearest rotation" in caplog.text
    # extrinsics files and config transforms take it; 2 decimals and a scaled matrix stay refused
    f = tmp_path / "extrinsics.json"
    f.write_text(json.dumps({"T_base_camera": T4.tolist()}))
    assert np.allclose(read_extrinsics(f), T, atol=1e-15)
    cfg = tmp_path / "cell.yaml"
    cfg.write_text(textwrap.dedent(f"""
        cameras:
          c: {{type: replay, path: .}}
        calibration:
          - camera: c
            fixed_T_base_camera: {json.dumps(T4.tolist())}
        """))
    got = np.asarray(load_config(cfg).calibration[0].fixed_T_base_camera)
    assert np.allclose(got, T, atol=1e-15)
    for bad in (_rounded(2), np.diag([1.5, 1.5, 1.5, 1.0])):
        f.write_text(json.dumps({"T_base_camera": bad.tolist()}))
        with pytest.raises(FrameIOError, match="rotation"):
            read_extrinsics(f)


def test_exact_transform_is_returned_unchanged():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    T[:3, 3] = [0.1, 0.2, 0.3]
    assert np.array_equal(T_from_json(T.tolist(), rounded=True), T)
