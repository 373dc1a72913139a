"""Scene preparation: the scene's normals are the ones Open3D estimates on the sampled scene,
whatever order they are computed in."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from cellctl.vision import recognize as rec
from cellctl.vision.preprocess import estimate_normals
from cellctl.vision.recognize_synth import cad_part, random_bin


def test_scene_normals_are_open3d_normals_of_each_point():
    """``prepare_scene`` estimates the normals on the points listed cell by cell (a voxel grid
    lists them in hash order, and the neighbour searches were 4x slower): every point keeps the
    normal Open3D gives it on the cloud as sampled, bit for bit, pointing to the camera."""
    mesh = cad_part()
    model = rec.prepare_model(mesh=mesh)
    sc = random_bin(mesh, 6, seed=5, spread=0.7, shape=(240, 320), fx=286.0, noise=0.0008)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    scene = rec.prepare_scene(sc.points, model, viewpoint=vp)
    A = scene.all_points
    ref = estimate_normals(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A)), radius=2 * model.step,
                           max_nn=40, orient="viewpoint", viewpoint=vp)
    ref = np.asarray(ref.normals)
    ref = rec._unit(ref)
    assert len(A) > 1000
    assert np.array_equal(scene.all_normals, ref)
    assert (np.einsum("ij,ij->i", scene.all_normals, vp - A) >= 0).all()


def test_pair_conflict_follows_the_rule_without_the_cut_test():
    """Two candidates conflict when they are at the same place or share their evidence, when more
    than half of one solid lies inside the other, or when their surfaces cut into each other and
    not both hold on their own evidence. The cut-into test is skipped when both hold (only the
    solid test can decide then): the answer for every pair of true and shifted poses is the
    rule's, taken from the full overlap test (shifted copies cut into the true parts or lie
    apart; the solid test itself is the same function either way)."""
    mesh = cad_part()
    model = rec.prepare_model(mesh=mesh)
    sc = random_bin(mesh, 5, seed=7, spread=0.6, shape=(240, 320), fx=286.0, noise=0.0008)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    scene = rec.prepare_scene(sc.points, model, viewpoint=vp)
    rng = np.random.default_rng(2)
    poses = []
    for T in sc.poses:
        poses.append(T)
        for f in (0.16, 0.22, 0.3):
            U = T.copy()
            u = rng.normal(size=3)
            U[:3, 3] += f * model.diameter * u / np.linalg.norm(u)
            poses.append(U)
    cands = []
    for T in poses:
        chk = rec._verify(model, scene, T)
        cands.append(rec._Candidate(T, "ppf", chk, T[:3, :3] @ model.centre + T[:3, 3]))
    kinds = set()
    for ms in (0.4, 0.0):      # 0: every candidate with support holds (the shortcut's case)
        params = rec.RecognitionParams(min_score=ms)
        sel = rec._Selection(model, scene, params, 10)
        ref = rec._Selection(model, scene, params, 10)
        for i, a in enumerate(cands):
            for b in cands[i + 1:]:
                if np.linalg.norm(a.centre - b.centre) < 0.15 * model.diameter:
                    continue
                shared = len(np.intersect1d(a.chk.support, b.chk.support))
                if shared > 0.3 * min(len(a.chk.support), len(b.chk.support)):
                    continue
                ov = ref._overlap(a, b)
                both = ref._holds(a, shared) and ref._holds(b, shared)
                kinds.add((ov, both))
                assert sel._pair_conflict(a, b) == (ov == 2 or (ov == 1 and not both))
    assert {(1, True), (1, False), (0, True), (0, False)} <= kinds
