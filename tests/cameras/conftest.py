"""Camera tests: one Open3D thread (the machine is shared)."""
from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_thread():
    try:
        import open3d as o3d
        o3d.utility.set_max_threads(1)
    except Exception:
        pass
    yield
