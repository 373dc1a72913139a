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
