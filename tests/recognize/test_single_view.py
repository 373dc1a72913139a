"""The single-view check of the scene (the free-space test needs one): a true single view full of
depth edges is one, two views of a surface (its back seen through it) are not."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from cellctl.vision import recognize as rec


def checker_view(n=400, fov=0.5, sq=0.010, base=0.8, lift=0.05):
    """A pixel grid of rays from the origin onto a checkerboard of 10 mm squares, every other one
    raised 50 mm towards the camera: a single view in which a sixth of the points share a
    visibility bin with a point of the near side of an edge."""
    u = np.linspace(-fov / 2, fov / 2, n)
    X, Y = np.meshgrid(u, u)
    d = np.stack([X, Y, np.ones_like(X)], -1).reshape(-1, 3)
    p = d * base
    raised = (np.floor(p[:, 0] / sq) + np.floor(p[:, 1] / sq)) % 2 == 0
    return d * np.where(raised, base - lift, base)[:, None]


def test_depth_edges_are_one_view_and_a_seen_through_back_is_not():
    model = rec.prepare_model(mesh=o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.05))
    P = checker_view()
    assert rec.prepare_scene(P, model, viewpoint=(0, 0, 0)).zbuf is not None   # 14% "hidden" before round 14
    back = P.copy()
    back[:, 2] = 1.9 - back[:, 2]          # the same surface mirrored behind itself
    assert rec.prepare_scene(np.vstack([P, back]), model, viewpoint=(0, 0, 0)).zbuf is None
