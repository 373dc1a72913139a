"""Scene points that lie near a placed model but not on any of its faces the camera could see
them on: the floor at the foot of a wall seen edge-on.

The verification counts a scene point as explained when it lies within the inlier distance of
the placed model, and the ring of unexplained points around the model as clutter where it
continues an explained point's surface smoothly (a part slid along a table). A wall the camera
sees edge-on (an L-bracket standing on the end of one plate, the other plate face-on on top) has
its side faces turned almost square to the camera: they count as facing it, and the floor points
at the wall's foot lie within the inlier distance of them. Those floor points were explained by
the wall, and the floor beyond them, which continues them smoothly, became clutter (0.4-0.65 on
true poses with a fitness of 1.0: the instances were lost). A scene point is not the model's
surface when none of its nearest model points within the inlier distance both faces the camera
and has a normal within 60 deg of the scene's normal there; like a point within reach of the
model's back faces only, it is then neither explained nor part of the ring.

Both this and ``in_plane`` apply to thin-walled models only (``thin_walled``); for other models
the ring test is as before.
"""
from __future__ import annotations

import numpy as np

_COS = 0.5   # normals more than 60 deg apart: not the same surface


def thin_walled(model) -> bool:
    """A mesh model most of whose sampled points are thin (``recognize_facing.thin_points``: an
    opposite-facing point within two sampling steps): a part of plates or sheet. The two tests
    below apply to such parts only; on thick parts (a 60 x 40 x 30 mm block beside 50 x 40 x 60
    mm boxes in ``test_recognize_clutter``) relaxing them let a block fitted on a box pass."""
    from cellctl.vision.recognize_facing import thin_points

    return bool(model.oriented) and float(thin_points(model).mean()) > 0.5


def off_surface(model, tree, q: np.ndarray, nm_first: np.ndarray, ns: np.ndarray, front: np.ndarray,
                thr: float) -> np.ndarray:
    """Per scene point (``q`` in the model frame, its unit normal ``ns`` in the model frame,
    ``nm_first`` the normal of its nearest dense model point): True when none of its 8 nearest
    dense model points within ``thr`` faces the camera (``front``) with a normal within 60 deg
    of ``ns``. ``tree``: the dense model's KD-tree. Only the points whose nearest model normal
    disagrees are queried further."""
    out = np.zeros(len(q), dtype=bool)
    if not thin_walled(model):
        return out
    odd = np.flatnonzero((nm_first * ns).sum(1) <= _COS)
    if len(odd) == 0:
        return out
    _, jk = tree.query(q[odd], k=8, distance_upper_bound=thr)
    ok = jk < len(model.dense)
    jj = np.where(ok, jk, 0)
    agree = (model.dense_normals[jj] * ns[odd][:, None, :]).sum(2) > _COS
    out[odd] = ~(ok & front[jj] & agree).any(1)
    return out


def in_plane(model, d: np.ndarray, n_model: np.ndarray, n_scene: np.ndarray, thr: float,
             noise: float) -> np.ndarray:
    """Whether ring points continue the plane of their nearest explained point: ``d`` the
    offsets from that point (N x 3), ``n_model`` the placed model's normal nearest to it,
    ``n_scene`` the scene's normal there. The offset is taken along the model's normal where the
    two are within 25 deg (the same face), else along the scene's (the model point nearest to a
    scene point at a face's edge can lie on the side face): at a face's edge the scene normal is
    estimated over the face and what lies beyond it (a plate lying on the floor: tilted by
    ~20 deg, the floor 5 mm below looked level with the face). The tolerance is three times the
    scene's noise (at least 0.3 sampling steps, at most the inlier distance ``thr``), not the
    inlier distance: a plate thinner than that, lying on a table, is not a part slid along the
    table. For a model that is not thin-walled, the offset along the scene's normal within
    ``thr`` (as before)."""
    if not thin_walled(model):
        return np.abs(np.einsum("ij,ij->i", n_scene, d)) < thr
    step = model.step
    same = np.abs(np.einsum("ij,ij->i", n_model, n_scene)) > 0.9
    n = np.where(same[:, None], n_model, n_scene)
    tol = min(thr, max(0.3 * step, 3.0 * noise))
    return np.abs(np.einsum("ij,ij->i", n, d)) < tol
