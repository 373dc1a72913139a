"""Thin, flat CAD parts: the 8 mm-plate L-bracket located in a cluttered single-view scan."""
from __future__ import annotations

import open3d as o3d
from conftest import pose_error

from cellctl.tasks.locate import locate_in_points
from cellctl.vision import models as Mo


def test_l_bracket_plates_are_told_apart_in_a_cluttered_view(tmp_path):
    # seed 5001: 43 % visible, noise 0.5 mm, 1 % outliers, boxes and a table; FPFH of the whole
    # model (both faces of each plate at once) placed this view 156 deg off
    mesh = Mo.l_bracket()
    mesh.compute_vertex_normals()
    path = tmp_path / "bracket.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    lib = Mo.ModelLibrary(tmp_path / "cache")
    tpl = lib.template(path, units="m")
    sc = Mo.synthetic_scene(mesh, seed=5001, template=tpl, noise_sigma=0.0005, outlier_fraction=0.01)
    res, _ = locate_in_points(sc.points, str(path), units="m", cache_dir=lib.cache_dir)
    ang, dist = pose_error(res.T_scene_model, sc.T_camera_model)
    assert ang < 2.0 and dist < 0.01 * tpl.diameter, (ang, dist)
    assert res.quality["confidence"] >= 0.35
