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
