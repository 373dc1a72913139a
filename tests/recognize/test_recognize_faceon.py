"""Plates seen face-on (round 19). An L-bracket of 5 mm plates seen along a model axis shows one
plain face: point pairs on it all have the same features, so the PPF vote has no peak at its
pose; ``recognize_planar`` lays the model's large faces on scene patches of their size. A plate
lying on the table has the table 5 mm below its face: the ring test took the table for the
face continuing (a part slid along the table) and the floor at the foot of a wall seen edge-on
for the wall's own surface (``recognize_ring``)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import on_table, pose_error
from scipy.spatial.transform import Rotation
from test_recognize_thin import l_bracket

from cellctl.vision import recognize as rec
from cellctl.vision import recognize_planar as planar

SPOTS = ((-0.09, -0.05), (0.08, -0.04), (-0.07, 0.08), (0.09, 0.07))


@pytest.fixture(scope="module")
def model():
    return rec.prepare_model(mesh=l_bracket()).warm()


def _scene(seed, base):
    return on_table(l_bracket(), SPOTS, np.random.default_rng(seed), height=0.7, noise=0.0008, base=base)


def _found(model, found, truth):
    return [any(a < 2 and t < 0.01 * model.diameter for a, t in
                (pose_error(i.T_scene_model, T, model.centre) for i in found)) for T in truth]


def test_model_faces_are_the_plates(model):
    """The bracket's four large faces (both sides of both plates), largest first; a curved
    part (the bunny-like sphere) has none."""
    import open3d as o3d

    faces = planar.model_faces(model)
    assert len(faces) == 4
    ext = sorted(tuple(np.round(f[4] * 1e3 / 10)) for f in faces)
    assert ext[-1][0] >= 8 and ext[0][0] >= 5, ext      # 90 / 85 and 65 / 60 mm long
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=30)
    sphere.compute_triangle_normals()
    assert planar.model_faces(rec.prepare_model(mesh=sphere)) == []


def test_plane_hypotheses_reach_face_on_plates(model):
    """Brackets on the free edge of the short plate, the long plate's plain outer face up: a
    plane hypothesis lies within 10 deg and 10 mm of every one."""
    pts, truth = _scene(0, Rotation.from_rotvec([np.pi, 0, 0]).as_matrix())
    scene = rec.prepare_scene(pts, model, viewpoint=(0, 0, 0))
    H = planar.plane_hypotheses(model, scene)
    for T in truth:
        best = min((pose_error(np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]), T, model.centre)
                    for R, t, _, _ in H), key=lambda e: e[0] + 1e3 * e[1])
        assert best[0] < 10 and best[1] < 0.01, best


@pytest.mark.parametrize("seed,base", [(0, Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()), (1, None)],
                         ids=["long-plate-up", "long-plate-on-table"])
def test_face_on_brackets_found(model, seed, base):
    """All four brackets found, nothing else (before: 3 of 4 with the long plate's outer face
    up, 2 of 4 lying on the long plate)."""
    pts, truth = _scene(seed, base)
    found = rec.recognize(model, pts, viewpoint=(0, 0, 0))
    assert all(_found(model, found, truth)), _found(model, found, truth)
    assert len(found) == len(truth)
