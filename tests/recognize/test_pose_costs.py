"""The per-pose costs of the rival decisions follow their definitions where the scene around an
instance reaches past the model's box (a long thin part: most of the ball around its centre is
off the part, and those points are not queried, only written as "nothing in reach")."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import on_table

from cellctl.vision import recognize as rec


@pytest.fixture(scope="module")
def rod_scene():
    mesh = o3d.geometry.TriangleMesh.create_box(0.12, 0.02, 0.016)
    mesh.translate(-mesh.get_center())
    mesh.compute_triangle_normals()
    model = rec.prepare_model(mesh=mesh)
    rng = np.random.default_rng(7)
    pts, poses = on_table(mesh, [(0.0, 0.0), (0.05, 0.04)], rng, height=0.5, noise=0.0005)
    scene = rec.prepare_scene(pts, model, viewpoint=(0.0, 0.0, 0.0))
    return model, scene, poses


def _nearest(P, q):
    d2 = ((q[:, None, :] - P[None, :, :]) ** 2).sum(-1)
    j = d2.argmin(1)
    return np.sqrt(d2[np.arange(len(q)), j]), j


def test_symmetry_cost_and_explained_points_by_definition(rod_scene):
    model, scene, poses = rod_scene
    T0 = poses[0]
    F = np.eye(4)
    F[:3, :3] = np.diag([-1.0, -1.0, 1.0])          # a half turn about the rod's short axis
    shifted = T0.copy()
    shifted[:3, 3] += [0.0, 0.0, 0.03]              # lifted off the table: nothing in reach
    poses_c = [T0, T0 @ F, shifted]
    got = rec._symmetry_cost(model, scene, poses_c)
    cap = model.step
    c = T0[:3, :3] @ model.centre + T0[:3, 3]
    Q = scene.fine[np.linalg.norm(scene.fine - c, axis=1) <= rec._model_radius(model) + model.step]
    want = []
    for T in poses_c:
        q = (Q - T[:3, 3]) @ T[:3, :3]
        d, j = _nearest(model.dense, q)
        e = np.abs(np.einsum("ij,ij->i", q - model.dense[j], model.dense_normals[j]))
        e = np.where(d < cap, np.minimum(e, cap), cap)
        want.append(float((e * e).sum()) / cap ** 2)
    assert len(Q) > 200
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[0] < got[2]                          # the true pose explains its points, the lifted one not

    for T in (T0, shifted):
        ex = rec._explained_fine(model, scene, T)
        cand = np.flatnonzero(np.linalg.norm(scene.fine - (T[:3, :3] @ model.centre + T[:3, 3]), axis=1)
                              <= rec._model_radius(model) + model.step)
        q = (scene.fine[cand] - T[:3, 3]) @ T[:3, :3]
        d2 = ((q[:, None, :] - model.dense[None, :, :]) ** 2).sum(-1)
        front = rec._facing(model.dense, model.dense_normals, T, scene.viewpoint)
        near8 = np.argsort(d2, axis=1)[:, :8]
        ok = (np.take_along_axis(d2, near8, 1) < (0.5 * model.step) ** 2) & front[near8]
        want_ex = cand[ok.any(1)]
        # the same points, but for ties at the reach's edge
        assert len(np.setxor1d(ex, want_ex)) <= max(2, 0.01 * len(want_ex))
        if T is T0:
            assert len(ex) > 100
        else:
            assert len(ex) < 0.1 * len(rec._explained_fine(model, scene, T0))
