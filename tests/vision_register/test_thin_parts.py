"""Thin, flat CAD parts: the 8 mm-plate L-bracket located in a cluttered single-view scan."""
from __future__ import annotations

import open3d as o3d
import pytest
from cellctl.tasks.locate import locate_in_points
from conftest import pose_error

from cellctl.vision import models as Mo


def _locate_part_view(tmp_path, seed, noise_sigma, mesh=None):
    """Locate ``mesh`` (default the L-bracket) in its synthetic cluttered view ``seed``: (result,
    pose error (deg, m), model diameter)."""
    mesh = Mo.l_bracket() if mesh is None else mesh
    mesh.compute_vertex_normals()
    path = tmp_path / "part.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    lib = Mo.ModelLibrary(tmp_path / "cache")
    tpl = lib.template(path, units="m")
    sc = Mo.synthetic_scene(mesh, seed=seed, template=tpl, noise_sigma=noise_sigma, outlier_fraction=0.01)
    res, _ = locate_in_points(sc.points, str(path), units="m", cache_dir=lib.cache_dir)
    return res, pose_error(res.T_scene_model, sc.T_camera_model), tpl.diameter


def test_l_bracket_plates_are_told_apart_in_a_cluttered_view(tmp_path):
    # seed 5001: 43 % visible, noise 0.5 mm, 1 % outliers, boxes and a table; FPFH of the whole
    # model (both faces of each plate at once) placed this view 156 deg off
    res, (ang, dist), D = _locate_part_view(tmp_path, 5001, 0.0005)
    assert ang < 2.0 and dist < 0.01 * D, (ang, dist)
    assert res.quality["confidence"] >= 0.35


def test_l_bracket_whose_descriptors_match_clutter_is_found_by_point_pair_voting(tmp_path):
    # seed 10001: 45 % visible, noise 1 mm; FPFH + RANSAC hypotheses only ever landed 35-165 deg
    # off (0.5 % of the descriptor matches are right), the point-pair voting finds the plates
    _, (ang, dist), D = _locate_part_view(tmp_path, 10001, 0.001)
    assert ang < 2.0 and dist < 0.01 * D, (ang, dist)


def test_point_pair_voting_finds_a_partial_noisy_view_of_a_plate_part():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cellctl.vision import register as R
    from cellctl.vision.features import uniform_keypoints
    from cellctl.vision.io import to_o3d
    from cellctl.vision.register import Features, coarse_ppf

    tpl = Mo.template_from_mesh(Mo.l_bracket(), seed=0)
    D = tpl.diameter
    v = D / 25
    rng = np.random.default_rng(7)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=11).as_matrix()
    T[:3, 3] = [0.05, -0.02, 0.6]
    P = tpl.points @ T[:3, :3].T + T[:3, 3]
    N = tpl.normals @ T[:3, :3].T
    seen = np.sum(N * -P, axis=1) > 0                      # faces turned to a camera at the origin
    P, N = P[seen] + rng.normal(0, 0.001, (seen.sum(), 3)), N[seen]
    sel = uniform_keypoints(P, v)
    scene = Features(to_o3d(P[sel], N[sel]), np.zeros((len(sel), 33)), v)
    hyps = coarse_ppf(to_o3d(tpl.points, tpl.normals), scene, v, D, top_k=3)
    errs = [pose_error(h.T, T) for h in hyps]
    assert any(a < 8.0 and d < 0.05 * D for a, d in errs), errs
    # identical inputs, identical hypotheses (table rebuilt from scratch)
    R._PPF_TABLES.clear()
    again = coarse_ppf(to_o3d(tpl.points, tpl.normals), scene, v, D, top_k=3)
    assert [h.T.tolist() for h in again] == [h.T.tolist() for h in hyps]


@pytest.mark.parametrize("seed", [2, 4])
def test_gear_turned_by_a_tooth_pitch_is_told_apart_by_its_missing_tooth_and_key(tmp_path, seed):
    # 12 teeth, one left out, a key on the hub, 31-33 % visible, noise 1 mm: a turn by a whole
    # number of pitches fits almost as well; the revolution search screened against the model
    # side selected at the current pose and kept it (these views came out 120 and 150 deg off)
    res, (ang, dist), D = _locate_part_view(tmp_path, seed, 0.001, mesh=Mo.gear())
    assert ang < 2.0 and dist < 0.01 * D, (ang, dist)
    # its pitch turns screen alike, so the step search is not cut short
    assert not res.info["revolution_search"].get("settled")


def test_l_bracket_revolution_search_settles_without_losing_accuracy(tmp_path):
    # the bracket has two near-equal principal extents, so the fine stage searches turns about an
    # axis; no turn more than 10 deg away screens within 60 % of the pose's own, so the step tries
    # are skipped: the pose must be as good as the full search's
    from cellctl.vision.register import LocateOptions, locate

    mesh = Mo.l_bracket()
    tpl = Mo.template_from_mesh(mesh, seed=0)
    sc = Mo.synthetic_scene(mesh, seed=1003, template=tpl, noise_sigma=0.0005, outlier_fraction=0.01)
    quick, full = (locate(tpl.to_o3d(), sc.points, options=LocateOptions(revolution_settle=r)) for r in (0.6, 0.0))
    assert quick.info["revolution_search"]["settled"]
    assert not full.info["revolution_search"].get("settled")
    for res in (quick, full):
        ang, dist = pose_error(res.T_scene_model, sc.T_camera_model)
        assert ang < 0.3 and dist < 0.0005, (ang, dist)
    ang, dist = pose_error(quick.T_scene_model, full.T_scene_model)
    assert ang < 0.1 and dist < 0.0003, (ang, dist)


def test_small_part_seen_close_is_not_marked_as_seen_through(tmp_path):
    # a 42 mm bracket 0.4 m from the camera (scan spacing 0.9 mm, noise 0.3 mm): comparing each
    # model point with the depth of its own pixel only counted silhouette points against the
    # table behind (free-space violation 0.044), lowering the confidence of a correct pose
    mesh = Mo.l_bracket(length=0.042, width=0.021, height=0.028, thickness=0.004)
    mesh.compute_vertex_normals()
    path = tmp_path / "small.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    lib = Mo.ModelLibrary(tmp_path / "cache")
    tpl = lib.template(path, units="m")
    sc = Mo.synthetic_scene(mesh, seed=2, template=tpl, noise_sigma=0.0003, outlier_fraction=0.01)
    res, _ = locate_in_points(sc.points, str(path), units="m", cache_dir=lib.cache_dir)
    ang, dist = pose_error(res.T_scene_model, sc.T_camera_model)
    assert ang < 2.0 and dist < 0.01 * tpl.diameter, (ang, dist)
    assert res.quality["free_space_violation"] < 0.01
    assert res.quality["confidence"] >= 0.35


def test_flange_seen_from_its_flat_side_is_not_kept_upside_down(tmp_path):
    # seed 5004: the flange's flat face seen, its hub hidden behind the plate, noise 0.5 mm; every
    # hypothesis put the plate upside down (180 deg, 12 mm: the plate thickness, the hub in front
    # of the face seen) until the flip test searched the pose turned about an in-plane axis
    import numpy as np
    from scipy.spatial.transform import Rotation

    from cellctl.vision.metrics import symmetric_pose_error

    mesh = Mo.flange()
    mesh.compute_vertex_normals()
    path = tmp_path / "flange.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    lib = Mo.ModelLibrary(tmp_path / "cache")
    tpl = lib.template(path, units="m")
    D = tpl.diameter
    sc = Mo.synthetic_scene(mesh, seed=5004, template=tpl, noise_sigma=0.0005, outlier_fraction=0.01)
    res, _ = locate_in_points(sc.points, str(path), units="m", cache_dir=lib.cache_dir)
    quarter = [np.r_[np.c_[Rotation.from_euler("z", 90 * k, degrees=True).as_matrix(), np.zeros(3)], [[0, 0, 0, 1]]]
               for k in (1, 2, 3)]
    ang, dist = symmetric_pose_error(res.T_scene_model, sc.T_camera_model, symmetries=quarter)
    assert ang < 2.0 and dist < 0.01 * D, (ang, dist)
    assert res.info["revolution_search"]["flipped"]
    assert res.quality["free_space_violation"] < 0.05
    assert res.quality["confidence"] >= 0.35


def test_worker_threads_do_not_change_the_pose(tmp_path):
    # the cluster RANSAC runs beside the voting, the early refinements and Open3D's two-thread
    # normals / FPFH must give the same pose, bit for bit, as everything in the calling thread
    import numpy as np

    from cellctl.vision.register import LocateOptions, locate

    mesh = Mo.l_bracket()
    tpl = Mo.template_from_mesh(mesh, seed=0)
    sc = Mo.synthetic_scene(mesh, seed=5001, template=tpl, noise_sigma=0.0005, outlier_fraction=0.01)
    runs = [locate(tpl.to_o3d(), sc.points, options=LocateOptions(threads=n)) for n in (1, 2)]
    assert runs[0].timings["confirmed"] == 0.0          # the cluster runs were made
    assert np.array_equal(runs[0].T_scene_model, runs[1].T_scene_model)
    assert runs[0].quality == runs[1].quality
    ang, dist = pose_error(runs[1].T_scene_model, sc.T_camera_model)
    assert ang < 2.0 and dist < 0.01 * tpl.diameter, (ang, dist)
