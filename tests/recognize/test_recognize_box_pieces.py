"""A clutter box is no part (round 20). Model fits on a large box's faces each explain a piece of
them, and on their own most of their clutter ring is the box face continuing; in their context
the other fits on the same box excused that ring and all of them passed (the audit's box
distractors: 16 false nuts, gears and brackets on 116 scenes). Two poses that are each a piece
of a larger surface no longer excuse each other (``recognize_excuse``)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import on_table, pose_error
from scipy.spatial.transform import Rotation
from test_recognize_noise import hex_nut

from cellctl.vision import recognize as rec
from cellctl.vision import recognize_excuse as excuse

NUTS = ((-0.10, -0.06), (0.09, -0.07), (-0.08, 0.08))


def _box(rng):
    e = np.array([0.09, 0.107, 0.107])
    box = o3d.geometry.TriangleMesh.create_box(*e)
    box.translate(-e / 2)
    box.rotate(Rotation.from_euler("z", rng.uniform(0, 3)).as_matrix(), center=(0, 0, 0))
    box.translate((0.08 + rng.uniform(-0.01, 0.01), 0.08 + rng.uniform(-0.01, 0.01), e[2] / 2))
    return [box]


def _scene(seed):
    """Three hex nuts on a table and a 90 x 107 x 107 mm box beside them, 0.7 m below a 640 x 480
    camera, 1.2 mm noise: (camera-frame points, true nut poses)."""
    return on_table(hex_nut(), NUTS, np.random.default_rng(seed), 0.7, 0.0012, clutter=_box)


def _nut_error(T_est, T_true, centre):
    """Pose error up to the prism's 12 proper symmetries (turns of 60 deg about its axis, z, and
    the flips about x)."""
    best = (1e9, 1e9)
    for k in range(6):
        for flip in (False, True):
            S = np.eye(4)
            S[:3, :3] = Rotation.from_euler("z", k * np.pi / 3).as_matrix() @ (np.diag([1.0, -1.0, -1.0]) if flip
                                                                               else np.eye(3))
            best = min(best, pose_error(T_est, T_true @ S, centre))
    return best


@pytest.fixture(scope="module")
def model():
    return rec.prepare_model(mesh=hex_nut()).warm()


@pytest.fixture(scope="module")
def box_scene():
    return _scene(0)


def test_nothing_on_the_box_and_every_nut_found(model, box_scene):
    """The three nuts within 5 deg and 2 % of the diameter, nothing else (before: 5 false
    instances on the box)."""
    pts, truth = box_scene
    found = rec.recognize(model, pts, viewpoint=(0, 0, 0))
    errs = [min((_nut_error(i.T_scene_model, T, model.centre) for i in found), key=lambda e: e[0] + 1e3 * e[1])
            for T in truth]
    assert all(a < 5 and t < 0.02 * model.diameter for a, t in errs), errs
    assert len(found) == len(truth), [round(i.score, 2) for i in found]


def test_a_box_face_fit_excuses_nobody(model, box_scene):
    """A nut laid into the box's top face (its top face flush with it) is a piece of a larger
    surface and excuses no other pose; the true nuts, refined from their poses, are not."""
    pts, truth = box_scene
    scene = rec.prepare_scene(pts, model, viewpoint=(0, 0, 0))
    for T in truth:
        chk = rec._verify(model, scene, rec._refine_fine(model, scene, T))
        assert not excuse.surface_piece(chk) and len(excuse.excuses(chk)) == len(chk.explained), chk.clutter()
    top = pts[pts[:, 2] < np.percentile(pts[:, 2], 3)]        # the box top: nearest to the camera
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])                    # the nut's axis towards the camera
    T[:3, 3] = np.median(top, axis=0) + (0.0, 0.0, 0.010)      # its top face in the box's
    chk = rec._verify(model, scene, rec._refine_fine(model, scene, T))
    assert chk.fitness > 0.8 and excuse.surface_piece(chk), (chk.fitness, chk.clutter())
    assert len(excuse.excuses(chk)) == 0
