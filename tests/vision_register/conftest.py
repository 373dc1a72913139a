"""Shared fixtures of the registration tests: data paths, ground truth, pose error helper."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data" / "registration"
SHARED = REPO.parent / "shared" / "data"

# bun045 -> bun000 (Stanford bun.conf, conjugate-quaternion convention; see SOURCES.md of the data)
T_BUN0_BUN4 = np.array([
    [0.826350588, -0.010600376, 0.563056248, -0.052021100],
    [0.004136681, 0.999910111, 0.012753743, -0.000383981],
    [-0.563140830, -0.008209879, 0.826320158, -0.010922300],
    [0, 0, 0, 1.0]])


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    import open3d as o3d

    o3d.utility.set_max_threads(1)


@pytest.fixture
def shared_pcl():
    p = SHARED / "pcl"
    if not (p / "milk_cartoon_all_small_clorox.pcd").exists():
        pytest.skip(f"shared data not found at {p} (needs ../shared/data/pcl next to the repo)")
    return p


@pytest.fixture
def shared_bunny():
    p = SHARED / "stanford-bunny"
    if not (p / "bun000.ply").exists():
        pytest.skip(f"shared data not found at {p} (needs ../shared/data/stanford-bunny next to the repo)")
    return p


def pose_error(T, T_true):
    """(rotation error deg, translation error m) between two 4x4 poses."""
    from cellctl.geometry import rotation_angle

    E = np.linalg.inv(np.asarray(T_true)) @ np.asarray(T)
    return float(np.degrees(rotation_angle(E[:3, :3]))), float(np.linalg.norm(E[:3, 3]))


def random_T(seed, t_range=0.5):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-t_range, t_range, 3)
    return T
