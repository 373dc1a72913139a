"""Reading and writing clouds and meshes: PCD variants, organized/NaN clouds, units, bad input."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import DATA

from cellctl.vision import io


def test_pcd_ascii_binary_compressed_read_the_same(tmp_path):
    ref = io.read_cloud(DATA / "milk.pcd")           # binary_compressed (LZF) from PCL
    assert len(ref) == 13704
    pcd = ref.to_o3d()
    for name, kw in (("a.pcd", dict(write_ascii=True)), ("b.pcd", dict()), ("c.pcd", dict(compressed=True))):
        assert o3d.io.write_point_cloud(str(tmp_path / name), pcd, **kw)
        back = io.read_cloud(tmp_path / name, units="m")
        assert np.allclose(back.points, ref.points, atol=1e-6)
    assert b"binary_compressed" in (tmp_path / "c.pcd").read_bytes()[:400]


def test_extra_fields_and_normals_are_kept():
    c = io.read_cloud(DATA / "bun0.pcd")             # x y z normal_x normal_y normal_z curvature
    assert len(c) == 397 and c.normals is not None
    assert np.allclose(np.linalg.norm(c.normals, axis=1), 1.0, atol=1e-3)


def test_organized_pcd_with_nan_keeps_grid_index(tmp_path):
    rows = ["1 2 3 7", "nan nan nan 0", "4 5 6 7", "nan nan nan 0", "nan nan nan 0", "7 8 9 7"]
    hdr = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
           "WIDTH 3\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 6\nDATA ascii\n")
    (tmp_path / "org.pcd").write_text(hdr + "\n".join(rows) + "\n")
    c = io.read_cloud(tmp_path / "org.pcd", units="m")
    assert c.organized_shape == (2, 3)
    assert c.grid_index.tolist() == [0, 2, 5]
    assert np.allclose(c.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


@pytest.mark.parametrize("content", ["", "not a point cloud\n", "VERSION 0.7\nFIELDS a b\nDATA ascii\n"])
def test_bad_files_raise_cloud_io_error(tmp_path, content):
    p = tmp_path / "bad.pcd"
    p.write_text(content)
    with pytest.raises(io.CloudIOError):
        io.read_cloud(p)


def test_all_nan_and_missing_raise(tmp_path):
    hdr = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
           "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\nnan nan nan\nnan nan nan\n")
    (tmp_path / "nan.pcd").write_text(hdr)
    with pytest.raises(io.CloudIOError, match="NaN"):
        io.read_cloud(tmp_path / "nan.pcd")
    with pytest.raises(io.CloudIOError, match="no such file"):
        io.read_cloud(tmp_path / "missing.ply")
    with pytest.raises(io.CloudIOError, match="unsupported"):
        io.read_cloud(DATA / "README.md")


def test_units_auto_detects_millimetres_and_metres(tmp_path):
    m = io.read_cloud(DATA / "bun4.pcd", units="auto")
    assert m.unit == "m" and m.scale == 1.0 and "metres" in m.unit_reason
    io.write_cloud(tmp_path / "mm.ply", m.points * 1000.0)
    mm = io.read_cloud(tmp_path / "mm.ply", units="auto")
    assert mm.unit == "mm" and "millimetres" in mm.unit_reason
    assert np.allclose(mm.points, m.points, atol=1e-6)
    forced = io.read_cloud(tmp_path / "mm.ply", units="m")
    assert np.allclose(forced.points, m.points * 1000.0, atol=1e-3)
    with pytest.raises(io.CloudIOError):
        io.read_cloud(tmp_path / "mm.ply", units="inch")


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_meshes_in_mm_are_read_in_metres(tmp_path, suffix):
    box = o3d.geometry.TriangleMesh.create_box(120.0, 60.0, 30.0)       # mm
    box.compute_triangle_normals()
    box.compute_vertex_normals()
    p = tmp_path / f"part{suffix}"
    assert o3d.io.write_triangle_mesh(str(p), box)
    cloud, mesh, info = io.read_model_info(p, units="auto")
    assert cloud is None and info["kind"] == "mesh" and info["unit"] == "mm"
    ext = np.asarray(mesh.vertices).max(0) - np.asarray(mesh.vertices).min(0)
    assert np.allclose(ext, [0.12, 0.06, 0.03], atol=1e-6)


def test_point_ply_is_a_cloud_and_write_refuses_empty(tmp_path):
    c = io.read_cloud(DATA / "bun4.pcd")
    io.write_cloud(tmp_path / "b.ply", c.points)
    cloud, mesh, info = io.read_model_info(tmp_path / "b.ply")
    assert mesh is None and info["kind"] == "cloud" and len(cloud) == len(c)
    with pytest.raises(io.CloudIOError):
        io.write_cloud(tmp_path / "e.ply", np.zeros((0, 3)))
