"""Final ICP under sensor noise (round 18): a small part (a 58 mm hex nut, sampled at ~3 mm) in a
ToF-like scene (1.8 mm noise) has fine-scene noise of about a third of the sampling step. With a
correspondence window of half a step the final ICP recovered only a third of an offset it started
from; its window and kernel now grow with the fine scene's noise (``_fine_noise``)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import on_table, pose_error
from scipy.spatial.transform import Rotation

from cellctl.vision import recognize as rec


def hex_nut():
    """A hexagonal prism 58 mm across the corners, 20 mm high, centred, metres."""
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=0.029, height=0.020, resolution=6, split=1)
    m.compute_triangle_normals()
    return m


@pytest.fixture(scope="module")
def nuts():
    """Five nuts lying on a table 0.6 m below the camera, turned and tilted up to 9 deg."""
    mesh = hex_nut()
    rng = np.random.default_rng(3)
    pts, truth = on_table(mesh, ((-0.10, -0.06), (0.09, -0.07), (-0.08, 0.08), (0.10, 0.07), (0.0, 0.0)), rng,
                          height=0.6, noise=0.0018)
    model = rec.prepare_model(mesh=mesh).warm()
    return model, rec.prepare_scene(pts, model, viewpoint=(0, 0, 0)), truth


def test_fine_icp_recovers_an_offset_under_noise(nuts):
    """Started 1 mm towards the camera and 1 deg off, the final ICP brings the nuts' centres to a
    median of 0.4 mm or less (the half-step window left 0.61-0.71 mm, median 0.69), none turned
    more than 2 deg."""
    model, scene, truth = nuts
    assert rec._fine_noise(scene) > 0.25 * model.step        # the case: noise a large part of the step
    rng = np.random.default_rng(0)
    errs = []
    for T in truth:
        ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
        T0 = T.copy()
        T0[:3, :3] = Rotation.from_rotvec(np.radians(1.0) * Rotation.random(random_state=rng).as_rotvec()
                                          / np.pi).as_matrix() @ T[:3, :3]
        T0[:3, 3] -= 0.001 * ray
        errs.append(pose_error(rec._refine_fine_pose(model, scene, T0), T, model.centre))
    a, t = np.array(errs).T
    assert np.median(t) < 0.0004 and a.max() < 2.0, errs


def test_fine_noise_follows_the_sensor():
    """The estimate grows with the sensor noise and stays below it (the fine scene averages the
    points of a cell)."""
    model = rec.prepare_model(mesh=hex_nut())
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.2, 0.2, (60000, 2))
    est = []
    for sigma in (0.0003, 0.0018):
        P = np.c_[xy, 0.6 + rng.normal(0, sigma, len(xy))]
        est.append(rec._fine_noise(rec.prepare_scene(P, model, viewpoint=(0, 0, 0))))
    assert est[0] < 0.0003 and 0.0004 < est[1] < 0.0018, est
