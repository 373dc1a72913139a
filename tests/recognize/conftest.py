"""Shared fixtures of the recognition / segmentation / measurement tests (real PCL data from ../shared)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared" / "data"


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import open3d as o3d

    o3d.utility.set_max_threads(1)


def shared_file(rel: str) -> Path:
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"real data {rel} not found under {SHARED} (the ../shared/data folder is absent)")
    return p


@pytest.fixture(scope="session")
def milk():
    """(model Cloud, scene Cloud) of the PCL correspondence-grouping scene; ground truth: identity."""
    from cellctl.vision.io import read_cloud

    return read_cloud(shared_file("pcl/milk.pcd")), read_cloud(shared_file("pcl/milk_cartoon_all_small_clorox.pcd"))


@pytest.fixture(scope="session")
def milk_model(milk):
    from cellctl.vision import recognize as rec

    return rec.prepare_model(milk[0].points)


def pose_error(T_est, T_true, centre):
    """(rotation error deg, error of the model centre in metres)."""
    from cellctl.geometry import rotation_angle

    T_est, T_true = np.asarray(T_est), np.asarray(T_true)
    c_est = T_est[:3, :3] @ centre + T_est[:3, 3]
    c_true = T_true[:3, :3] @ centre + T_true[:3, 3]
    return np.degrees(rotation_angle(T_est[:3, :3], T_true[:3, :3])), float(np.linalg.norm(c_est - c_true))


def on_table(mesh, spots, rng, height: float, noise: float, base=None, clutter=None):
    """``mesh`` laid on a table at each (x, y) of ``spots`` (turned about the vertical at random,
    tilted up to 0.15 rad; ``base`` a rotation applied first), ray-cast by a 640 x 480 camera
    ``height`` m above with ``noise`` m of depth noise: (camera-frame points, true poses).
    ``clutter(rng)``, if given, returns more meshes (not parts) placed after the parts."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from cellctl.vision.recognize_synth import render

    poses, meshes = [], []
    for x, y in spots:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("zyx", [rng.uniform(0, 2 * np.pi), rng.uniform(-0.15, 0.15),
                                                rng.uniform(-0.15, 0.15)]).as_matrix()
        if base is not None:
            T[:3, :3] = T[:3, :3] @ base
        m = o3d.geometry.TriangleMesh(mesh)
        m.transform(T)
        T[:3, 3] = [x, y, -np.asarray(m.vertices)[:, 2].min()]
        m = o3d.geometry.TriangleMesh(mesh)
        m.transform(T)
        poses.append(T)
        meshes.append(m)
    if clutter is not None:
        meshes += list(clutter(rng))
    K = np.array([[572.4, 0, 320], [0, 572.4, 240], [0, 0, 1.0]])
    pts, _, _, T_wc = render(meshes, 0.5, K=K, height=height, noise=noise, rng=rng)
    T_cw = np.linalg.inv(T_wc)
    return pts, [T_cw @ T for T in poses]
