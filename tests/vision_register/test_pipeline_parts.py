"""Preprocessing, segmentation, keypoints and registration building blocks on synthetic geometry."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import pose_error, random_T

from cellctl.vision import features as F
from cellctl.vision import preprocess as pp
from cellctl.vision import register as R
from cellctl.vision import segment as S


def _box_cloud(size=(0.2, 0.1, 0.05), n=20000, seed=0):
    m = o3d.geometry.TriangleMesh.create_box(*size)
    o3d.utility.random.seed(seed)
    return m.sample_points_uniformly(n, use_triangle_normal=True)


def _table_scene(seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.5, 0.5, (20000, 2))
    table = np.c_[xy, rng.normal(0, 0.001, len(xy))]
    wall = np.c_[rng.uniform(-0.5, 0.5, 5000), np.full(5000, 0.5), rng.uniform(0, 0.4, 5000)]
    objs = []
    for cx in (-0.25, 0.0, 0.25):
        objs.append(np.asarray(_box_cloud((0.06, 0.06, 0.08), 3000, seed).points) + [cx, 0, 0])
    return np.vstack([table, wall, *objs])


def test_crop_pass_through_and_outlier_filters():
    rng = np.random.default_rng(1)
    pts = np.vstack([rng.normal(0, 0.01, (2000, 3)), rng.uniform(-1, 1, (40, 3))])
    pcd = pp.as_pcd(pts)
    assert len(pp.pass_through(pcd, "z", -0.05, 0.05).points) < len(pts)
    inside = pp.crop_box(pcd, [-0.05] * 3, [0.05] * 3)
    assert np.all(np.abs(pp.points_of(inside)) <= 0.05)
    kept = pp.points_of(pp.remove_statistical_outliers(pcd, 20, 2.0))
    assert len(kept) >= 1950 and np.abs(kept).max() < 0.2
    kept = pp.points_of(pp.remove_radius_outliers(pcd, 0.02, 5))
    assert len(kept) >= 1950 and np.abs(kept).max() < 0.2
    with pytest.raises(ValueError):
        pp.pass_through(pcd, "w", 0, 1)


def test_voxel_grid_and_viewpoint_normals():
    pts = _table_scene()[:20000] + [0, 0, 1.0]        # table 1 m in front of a camera at the origin
    down = pp.voxel_down(pts, 0.02)
    assert 1500 < len(down.points) < 3500
    n = np.asarray(pp.estimate_normals(down, 0.05, orient="viewpoint").normals)
    assert np.mean(n[:, 2] < -0.9) > 0.95                # facing the camera (towards -z)
    # two separate spheres sampled all round: outward per cluster
    s = o3d.geometry.TriangleMesh.create_sphere(0.05).sample_points_uniformly(3000)
    two = np.vstack([np.asarray(s.points), np.asarray(s.points) + [0.3, 0, 0]])
    out = pp.estimate_normals(two, 0.02, orient="cluster-outward", cluster_tolerance=0.03)
    p, n = pp.points_of(out), np.asarray(out.normals)
    c = np.where(p[:, :1] > 0.15, [[0.3, 0, 0]], [[0, 0, 0]])
    assert np.mean(np.sum((p - c) * n, axis=1) > 0) > 0.99


def test_planes_with_orientation_constraint_and_clusters():
    pts = _table_scene()
    horizontal = S.fit_plane(pts, 0.004, axis=(0, 0, 1), max_angle_deg=10, seed=0)
    assert abs(horizontal.normal[2]) > 0.99 and len(horizontal.inliers) > 19000
    vertical = S.fit_plane(pts, 0.004, axis=(0, 1, 0), max_angle_deg=10, seed=0)
    assert abs(vertical.normal[1]) > 0.99
    rest, planes = S.remove_planes(pts, 0.004, max_planes=3, min_inliers=3000, min_extent=0.3)
    assert len(planes) == 2
    clusters = S.euclidean_clusters(pts[rest], 0.01, min_points=100)
    assert len(clusters) == 3
    centres = sorted(pts[rest][c].mean(0)[0] for c in clusters)
    assert np.allclose(centres, [-0.22, 0.03, 0.28], atol=0.02)
    assert len(S.dominant_cluster(pts[rest], 0.01)) == len(clusters[0])


def test_harris_corners_uniform_iss_and_fpfh():
    pc = _box_cloud()
    kp = F.harris3d_keypoints(pc, 0.01, rel_threshold=0.3)
    corners = np.array([[x, y, z] for x in (0, 0.2) for y in (0, 0.1) for z in (0, 0.05)])
    assert len(kp) == 8
    d = np.linalg.norm(kp[:, None] - corners[None], axis=-1).min(1)
    assert d.max() < 0.006
    idx = F.uniform_keypoints(pc, 0.02)
    p = pp.points_of(pc)
    cells = np.unique(np.floor((p - p.min(0)) / 0.02), axis=0)
    assert len(idx) == len(cells) == len(np.unique(np.floor((p[idx] - p.min(0)) / 0.02), axis=0))
    assert len(F.iss_keypoints(pc, 0.01, 0.01)) > 0
    f = F.fpfh(pp.voxel_down(pc, 0.005), 0.025)
    assert f.shape[1] == 33 and np.all(np.isfinite(f))


def test_kabsch_and_constellation_resolve_symmetric_duplicates():
    # an asymmetric L-shaped block: its corners have near-equal distance sets under flips
    m = o3d.geometry.TriangleMesh.create_box(0.2, 0.1, 0.05)
    m += o3d.geometry.TriangleMesh.create_box(0.05, 0.1, 0.12)
    o3d.utility.random.seed(0)
    model = m.sample_points_uniformly(30000, use_triangle_normal=True)
    T = random_T(3, 0.3)
    scene = o3d.geometry.PointCloud(model).transform(T)
    assert np.allclose(R.kabsch(pp.points_of(model)[:50], pp.points_of(scene)[:50]), T, atol=1e-9)
    kp_m = F.harris3d_keypoints(model, 0.012, rel_threshold=0.3)
    rng = np.random.default_rng(0)
    kp_s = (kp_m[:6] @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, 0.001, (6, 3))
    res = R.coarse_constellation(kp_m, kp_s, tolerance=0.006, src_verify=pp.voxel_down(model, 0.005),
                                 dst_verify=pp.voxel_down(scene, 0.005), verify_distance=0.006)
    assert res
    ang, dist = pose_error(res[0].T, T)
    assert ang < 2.0 and dist < 0.005


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane", "gicp"])
def test_icp_variants_converge_from_a_nearby_pose(method):
    from scipy.spatial.transform import Rotation

    mesh = o3d.geometry.TriangleMesh.create_box(0.2, 0.1, 0.05)
    mesh += o3d.geometry.TriangleMesh.create_sphere(0.04).translate((0.1, 0.05, 0.05))
    o3d.utility.random.seed(1)
    model = mesh.sample_points_uniformly(8000, use_triangle_normal=True)
    T = random_T(5, 0.2)
    scene = pp.estimate_normals(o3d.geometry.PointCloud(model).transform(T), 0.01, orient="none")
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec([0.05, -0.04, 0.03]).as_matrix()
    off[:3, 3] = [0.008, -0.005, 0.004]
    r = R.refine_icp(model, scene, T @ off, 0.03, method=method, kernel="tukey", max_iterations=80)
    ang, dist = pose_error(r.T, T)
    assert ang < 0.5 and dist < 0.002, (method, ang, dist)
    ms = R.refine_multiscale(model, scene, T @ off, [0.01, 0.005, 0], method="point_to_plane")
    assert pose_error(ms.T, T)[1] < 0.002


def test_ransac_and_fgr_align_bunny_scans_with_features():
    from conftest import DATA, T_BUN0_BUN4

    from cellctl.vision import io

    a = io.read_cloud(DATA / "bun4.pcd").points
    b = io.read_cloud(DATA / "bun0.pcd").points
    v = pp.diameter(a) / 25
    fa = R.prepare_features(a, v)
    fb = R.prepare_features(b, v)
    r1 = R.coarse_ransac(fa, fb, 1.5 * v, seed=0)
    r2 = R.coarse_ransac(fa, fb, 1.5 * v, seed=0)
    assert np.array_equal(r1.T, r2.T)                                # seeded: reproducible
    fine = R.refine_icp(a, b, r1.T, 0.01, method="point_to_point", kernel=None)
    ang, dist = pose_error(fine.T, T_BUN0_BUN4)
    assert ang < 2.0 and dist < 0.005
    g = R.coarse_fgr(fa, fb, 1.5 * v)
    assert np.all(np.isfinite(g.T))


def test_small_overlap_scan_pair_goes_to_the_finer_search(shared_bunny):
    """bun090 -> bun000 (about a third of each scan overlaps): the usual voxel's two RANSAC runs
    disagree, the finer search is made and its pose is within 1 deg / 1 mm of the Stanford
    alignment; one and two worker threads give the same pose bit for bit."""
    from cellctl.vision import io

    # bun090 -> bun000 (Stanford bun.conf, same convention as T_BUN0_BUN4)
    G = np.array([[-0.003101617, 0.000374929, 0.999995120, 0.000022076],
                  [-0.001326438, 0.999999048, -0.000379044, -0.000033461],
                  [-0.999994310, -0.001327608, -0.003101117, -0.000072088], [0, 0, 0, 1.0]])
    m = io.read_cloud(shared_bunny / "bun090.ply").points
    s = io.read_cloud(shared_bunny / "bun000.ply").points
    with pp.open3d_threads(1):
        assert R.locate_once(m, s, confirmed_only=True) is None
    runs = [R.locate(m, s, options=R.LocateOptions(threads=n)) for n in (2, 1)]
    r = runs[0]
    ang, dist = pose_error(r.T_scene_model, G)
    assert ang < 1.0 and dist < 1e-3, (ang, dist)
    assert r.info["retried"] and r.info["voxel"] < r.info["diameter"] / 30
    assert r.quality["confidence"] >= R.LocateOptions().retry_below
    assert np.array_equal(r.T_scene_model, runs[1].T_scene_model)
