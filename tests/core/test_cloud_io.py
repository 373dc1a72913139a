"""PCD files of every valid coordinate type read to the same points (read_cloud)."""
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from cellctl.vision import io as vio

DATA = Path(__file__).resolve().parents[1] / "data" / "registration"


def _o3d_points(path):
    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def _literal_lzf(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (32 bytes each)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def _write_pcd(path, pts, mode, dtype="<f8"):
    n = len(pts)
    size = np.dtype(dtype).itemsize
    kind = {"f": "F", "i": "I", "u": "U"}[np.dtype(dtype).kind]
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE {size} {size} {size}\nTYPE {kind} {kind} {kind}\n"
            f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n").encode()
    arr = np.asarray(pts, dtype=dtype)
    if mode == "ascii":
        body = "\n".join(" ".join(repr(float(v)) for v in row) for row in arr).encode() + b"\n"
    elif mode == "binary":
        body = arr.tobytes()
    else:
        plain = np.ascontiguousarray(arr.T).tobytes()  # binary_compressed stores field after field
        comp = _literal_lzf(plain)
        body = np.array([len(comp), len(plain)], dtype="<u4").tobytes() + comp
    Path(path).write_bytes(head + body)


def test_lzf_reader_matches_open3d_on_a_pcl_written_compressed_file():
    path = DATA / "milk.pcd"
    hdr = vio._pcd_header(path)
    assert hdr["format"] == "binary_compressed"
    pts, _ = vio._read_pcd_numpy(path, hdr)
    ref = _o3d_points(path)
    assert pts.shape == ref.shape
    np.testing.assert_allclose(pts, ref, atol=1e-7)


def test_ascii_reader_matches_open3d_with_normals():
    path = DATA / "bun0.pcd"
    pts, normals = vio._read_pcd_numpy(path, vio._pcd_header(path))
    pcd = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(pts, np.asarray(pcd.points), atol=1e-6)
    np.testing.assert_allclose(normals, np.asarray(pcd.normals), atol=1e-6)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_double_coordinates_are_read(tmp_path, mode):
    ref = _o3d_points(DATA / "milk.pcd").astype(np.float64) + 0.123456789012
    path = tmp_path / f"f8_{mode}.pcd"
    _write_pcd(path, ref, mode)
    cloud = vio.read_cloud(path, units="m")
    assert len(cloud) == len(ref)
    np.testing.assert_allclose(cloud.points, ref, atol=1e-12)


def test_integer_millimetre_coordinates_are_read_and_scaled(tmp_path):
    ref = np.round(_o3d_points(DATA / "milk.pcd") * 1000.0 + 1000.0)
    path = tmp_path / "i4.pcd"
    _write_pcd(path, ref, "binary", dtype="<i4")
    cloud = vio.read_cloud(path, units="auto")
    assert cloud.unit == "mm"
    np.testing.assert_allclose(cloud.points, ref / 1000.0, atol=1e-12)


def test_truncated_double_file_is_bad_input(tmp_path):
    path = tmp_path / "short.pcd"
    _write_pcd(path, np.ones((100, 3)), "binary")
    path.write_bytes(path.read_bytes()[:-80])
    with pytest.raises(vio.CloudIOError, match="truncated|shorter"):
        vio.read_cloud(path)
