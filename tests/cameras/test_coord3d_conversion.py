"""Coord3D buffer -> Frame conversion (Scan3d scale/offset/invalid, planar/interleaved, 2D parts)."""
from __future__ import annotations

import numpy as np
import pytest

from cellctl.drivers.camera.structured_light import Scan3d, assemble_frame, decode_part, read_scan3d_coordinates
from cellctl.errors import DeviceFault, DeviceUnavailable
from cellctl.frame import Intrinsics, depth_to_points

INTR = Intrinsics(8, 6, 10.0, 11.0, 3.5, 2.5)


def _grid_mm():
    v, u = np.indices((6, 8), dtype=np.float64)
    z = 800.0 + 10 * u + 5 * v
    return np.stack([(u - INTR.cx) * z / INTR.fx, (v - INTR.cy) * z / INTR.fy, z], -1)


def test_abc16_with_scale_offset_and_invalid_value():
    xyz = _grid_mm()
    scale, offset = [0.05, 0.05, 0.02], [-400.0, -300.0, 100.0]
    raw = np.round((xyz - offset) / scale).astype("<u2")
    raw[0, 0] = 0                    # Scan3dInvalidDataValue 0 on C
    s = Scan3d(unit_m=0.001, scale=scale, offset=offset, invalid_value=0.0)
    part = decode_part(raw.tobytes(), "Coord3D_ABC16", 8, 6)
    f = assemble_frame([("Coord3D_ABC16", part)], s, camera_id="c", stamp=0.0, intrinsics=INTR,
                       max_invalid_fraction=0.5)
    ok = np.ones((6, 8), bool)
    ok[0, 0] = False
    assert f.depth[0, 0] == 0 and len(f.points) == 47
    np.testing.assert_allclose(f.points, xyz[ok] / 1000, atol=3e-5)        # within the raw quantum
    assert abs(f.meta["invalid_fraction"] - 1 / 48) < 1e-12 and not f.meta["too_many_invalid"]


def test_planar_and_interleaved_float_clouds_agree_and_intrinsics_are_fitted():
    xyz = _grid_mm().astype("<f4")
    planar = np.moveaxis(xyz, -1, 0).tobytes()
    a = decode_part(xyz.tobytes(), "Coord3D_ABC32f", 8, 6)
    b = decode_part(planar, "Coord3D_ABC32f_Planar", 8, 6)
    np.testing.assert_array_equal(a, b)
    f = assemble_frame([("Coord3D_ABC32f_Planar", b)], Scan3d(), camera_id="c", stamp=0.0, intrinsics=None,
                       max_invalid_fraction=1.0)
    assert f.meta["intrinsics_source"] == "pinhole fit"
    assert abs(f.intrinsics.fx - INTR.fx) < 1e-3 and abs(f.intrinsics.cy - INTR.cy) < 1e-3


def test_depth_map_with_color_and_confidence_parts():
    z = (_grid_mm()[..., 2] * 10).astype("<u2")              # 0.1 mm units
    bgr = np.zeros((6, 8, 3), np.uint8)
    bgr[..., 0] = 255                                          # blue in BGR order
    conf = np.full((6, 8), 7, np.uint8)
    s = Scan3d(unit_m=0.001, scale=[1, 1, 0.1], offset=[0, 0, 0], invalid_value=0.0)
    f = assemble_frame([("Coord3D_C16", z), ("BGR8", bgr), ("Confidence8", conf)], s, camera_id="c", stamp=0.0,
                       intrinsics=INTR, max_invalid_fraction=0.5)
    np.testing.assert_allclose(f.depth, _grid_mm()[..., 2] / 1000, atol=1e-6)
    np.testing.assert_allclose(f.points, depth_to_points(f.depth, INTR), atol=1e-6)
    assert f.color[0, 0].tolist() == [0, 0, 255]               # stored as RGB
    np.testing.assert_array_equal(f.confidence, conf)


def test_unusable_buffers_are_refused():
    with pytest.raises(DeviceFault, match="needs intrinsics"):
        assemble_frame([("Coord3D_C32f", np.ones((6, 8), np.float32))], Scan3d(), camera_id="c", stamp=0.0,
                       intrinsics=None, max_invalid_fraction=1.0)
    with pytest.raises(DeviceFault, match="no range data"):
        assemble_frame([("Mono8", np.ones((6, 8), np.uint8))], Scan3d(), camera_id="c", stamp=0.0,
                       intrinsics=INTR, max_invalid_fraction=1.0)
    with pytest.raises(DeviceUnavailable, match="incomplete"):
        decode_part(b"\0" * 10, "Coord3D_C16", 8, 6)
    with pytest.raises(DeviceFault, match="not supported"):
        decode_part(b"\0" * 96, "YUV422_8", 8, 6)


def test_scan3d_features_are_read_per_coordinate():
    """Each coordinate's scale and offset come from the features while the selector points at it;
    the invalid value only from C and only when its flag is set; a coordinate the selector refuses
    keeps the defaults."""
    features = {"CoordinateA": {"Scan3dCoordinateScale": 0.05, "Scan3dCoordinateOffset": -400.0},
                "CoordinateB": {"Scan3dCoordinateScale": 0.07, "Scan3dCoordinateOffset": -300.0,
                                "Scan3dInvalidDataFlag": True, "Scan3dInvalidDataValue": 7.0},
                "CoordinateC": {"Scan3dCoordinateScale": 0.02, "Scan3dCoordinateOffset": 100.0,
                                "Scan3dInvalidDataFlag": True, "Scan3dInvalidDataValue": 65535.0}}
    selected = []

    def select(coord):
        selected.append(coord)
        return coord != "CoordinateB"

    def get(name, default):
        return features[selected[-1]].get(name, default)

    s = read_scan3d_coordinates(Scan3d(unit_m=0.001), select, get)
    assert selected == ["CoordinateA", "CoordinateB", "CoordinateC"]
    assert s.scale == [0.05, 1.0, 0.02] and s.offset == [-400.0, 0.0, 100.0]
    assert s.invalid_value == 65535.0 and s.unit_m == 0.001
    features["CoordinateC"]["Scan3dInvalidDataFlag"] = False
    assert read_scan3d_coordinates(Scan3d(), select, get).invalid_value is None
