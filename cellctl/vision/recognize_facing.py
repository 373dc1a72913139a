"""The hypothesis ICP's source without the hidden backs of thin walls.

Point-to-plane ICP pairs each model point with the nearest scene point within its distance (two
sampling steps in the first stage) whatever the two normals. A model point on a face turned away
from the camera is never seen, yet when a face of the model's other side lies within that
distance in front of it (a thin wall: the back of a plate, the far side of a tooth or a key) it
is paired with that face's scene points and pulls the model towards the camera: a 5 mm plate
sampled at 6 mm has its back face one step behind its front face, and a true pose of the audit's
L-bracket refined this way slid 5 mm and turned 7 deg. With a mesh model (outward normals) and a
known camera centre those points are left out of the source: the *thin* points (an opposite-
facing model point within two sampling steps) whose outward normal faces away from the camera at
the pose the stage starts from. Backs farther behind (a thick part's far side) stay, as before.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def thin_points(model) -> np.ndarray:
    """Per point of ``model.points``: whether a model point facing the other way (normals more
    than 120 deg apart) lies within two sampling steps of it (cached on the model)."""
    key = "thin_points"
    if key not in model._cache:
        P, N = model.points, model.normals
        pairs = cKDTree(P).query_pairs(2.0 * model.step, output_type="ndarray")
        pairs = pairs[(N[pairs[:, 0]] * N[pairs[:, 1]]).sum(1) < -0.5]
        thin = np.zeros(len(P), dtype=bool)
        thin[pairs.ravel()] = True
        model._cache[key] = thin
    return model._cache[key]


def facing_source(model, T: np.ndarray, eye: np.ndarray, min_points: int = 10):
    """An Open3D cloud of ``model.points`` without the thin points that face away from ``eye``
    (scene frame) at pose ``T``; None when no point is left out (the caller's full source) or
    fewer than ``min_points`` would remain."""
    import open3d as o3d

    thin = thin_points(model)
    if not thin.any():
        return None
    R, t = T[:3, :3], T[:3, 3]
    e = R.T @ (np.asarray(eye, dtype=np.float64) - t)   # the camera centre in the model frame
    drop = thin & (((e - model.points) * model.normals).sum(1) <= 0)
    if not drop.any() or len(drop) - drop.sum() < min_points:
        return None
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points[~drop]))
