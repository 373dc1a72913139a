"""A model given as a cloud sampled all round the part (a CAD export) is located like its mesh."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import pose_error

from cellctl.cli import main
from cellctl.vision import io
from cellctl.vision import models as Mo


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CELLCTL_CACHE_DIR", str(tmp_path / "cache"))


def test_all_round_cloud_gets_outward_normals_and_a_scan_is_left_as_a_scan():
    import open3d as o3d

    # a torus: a third of its outward normals point towards the centroid (the inner ring)
    mesh = o3d.geometry.TriangleMesh.create_torus(0.05, 0.015, 60, 30)
    mesh.compute_triangle_normals()
    pts, nrm = Mo.sample_mesh(mesh, 0.001, seed=3)
    assert np.mean(np.sum((pts - pts.mean(0)) * nrm, axis=1) < 0) > 0.25
    est = Mo.complete_cloud_normals(pts)
    assert est is not None
    assert np.mean(np.sum(est * nrm, axis=1) > 0.5) > 0.98
    # normals given inverted are flipped as a whole
    assert np.mean(np.sum(Mo.complete_cloud_normals(pts, -nrm) * nrm, axis=1) > 0.99) > 0.99
    sc = Mo.synthetic_scene(Mo.l_bracket(), seed=2, clutter=0, table=False, noise_sigma=0.0005,
                            outlier_fraction=0.0)
    assert Mo.complete_cloud_normals(sc.points) is None


def test_model_cloud_without_normals_in_mm_gives_the_mesh_pose(tmp_path, capsys):
    mesh = Mo.l_bracket()
    tpl = Mo.template_from_mesh(mesh)
    sc = Mo.synthetic_scene(mesh, seed=5, template=tpl, noise_sigma=0.001, outlier_fraction=0.01)
    pts, _ = Mo.sample_mesh(mesh, tpl.diameter / 110.0, seed=7)
    io.write_cloud(tmp_path / "model_mm.pcd", pts * 1000.0)
    io.write_cloud(tmp_path / "scene.ply", sc.points)
    rc = main(["locate", "--model", str(tmp_path / "model_mm.pcd"), "--scene", str(tmp_path / "scene.ply"),
               "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    rot, trans = pose_error(json.loads(out)["T_scene_model"], sc.T_camera_model)
    assert rot < 2.0 and trans < 0.01 * tpl.diameter, (rot, trans)
