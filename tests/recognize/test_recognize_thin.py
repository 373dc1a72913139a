"""Thin-walled parts (round 18): an L-bracket of 5 mm plates, sampled at ~6 mm, has the back of
each plate within the hypothesis ICP's reach of its front. Seen face-on, those unseen back faces
used to pull a true pose towards the camera and turn it (2-4 deg, 2.5-5 mm here); the ICP now
leaves out the thin points that face away from the camera (``recognize_facing``)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import on_table, pose_error
from scipy.spatial.transform import Rotation

from cellctl.vision import recognize as rec
from cellctl.vision import recognize_facing as facing
from cellctl.vision.recognize_synth import cad_part


def l_bracket():
    """Two 5 mm plates at a right angle (90 x 50 and 65 x 50 mm), centred, metres."""
    a = o3d.geometry.TriangleMesh.create_box(0.090, 0.050, 0.005)
    b = o3d.geometry.TriangleMesh.create_box(0.005, 0.050, 0.065)
    m = a + b
    m.translate(-m.get_axis_aligned_bounding_box().get_center())
    m.compute_triangle_normals()
    return m


@pytest.fixture(scope="module")
def face_on():
    """Four brackets standing on the free edge of the long plate, the short plate's outer face
    towards a camera 0.7 m above (turned about the vertical, tilted up to 9 deg), 1.5 mm noise."""
    mesh = l_bracket()
    rng = np.random.default_rng(0)
    up = Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix()   # model -x towards the camera
    pts, truth = on_table(mesh, ((-0.09, -0.05), (0.08, -0.04), (-0.07, 0.08), (0.09, 0.07)), rng,
                          height=0.7, noise=0.0015, base=up)
    model = rec.prepare_model(mesh=mesh).warm()
    return model, pts, truth


def test_thin_points_only_where_a_wall_is_thin():
    """The plates' points are thin (the other face within two sampling steps); the bench's CAD
    part (a 12 mm plate, boss and rib at a 5.3 mm step) has a few (the rib), a solid block none."""
    b = rec.prepare_model(mesh=l_bracket())
    assert facing.thin_points(b).mean() > 0.9
    assert facing.thin_points(rec.prepare_model(mesh=cad_part())).mean() < 0.3
    box = o3d.geometry.TriangleMesh.create_box(0.06, 0.05, 0.04)
    box.compute_triangle_normals()
    assert not facing.thin_points(rec.prepare_model(mesh=box)).any()


def test_hypothesis_icp_holds_a_face_on_thin_plate(face_on):
    """From the true pose, the hypothesis ICP stays within 1.5 deg and 2 mm (it slid 2.4-5.2 mm
    and turned 2.1-3.5 deg when the back faces were in its source)."""
    model, pts, truth = face_on
    scene = rec.prepare_scene(pts, model, viewpoint=(0, 0, 0))
    for T in truth:
        a, t = pose_error(rec._icp(model, scene, T), T, model.centre)
        assert a < 1.5 and t < 0.002, (a, t)


def test_face_on_thin_brackets_found(face_on):
    """Every bracket is reported within 2 deg and 1% of the diameter (3 of 4 before), nothing else."""
    model, pts, truth = face_on
    found = rec.recognize(model, pts, viewpoint=(0, 0, 0))
    hit = [any(a < 2 and t < 0.01 * model.diameter for a, t in
               (pose_error(i.T_scene_model, T, model.centre) for i in found)) for T in truth]
    assert all(hit), hit
    assert len(found) == len(truth)
