"""Shared helpers for the camera driver tests (replay, capture, Xtion, structured light)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared(*parts) -> Path:
    """A path in ../shared/data; the test is skipped when it is absent (fresh clone elsewhere)."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not present: {p}")
    return p


def write_yaml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def run_cli(argv, capsys):
    """Run `cellctl ...` in-process; returns (exit code, parsed JSON stdout or None, stderr)."""
    from cellctl.cli import main

    rc = main(argv)
    out, err = capsys.readouterr()
    doc = json.loads(out) if out.strip() else None
    return rc, doc, err


@pytest.fixture(autouse=True)
def _one_thread():
    try:
        import open3d as o3d
        o3d.utility.set_max_threads(1)
    except Exception:
        pass
    yield


def synthetic_depth(h=48, w=64, seed=0) -> np.ndarray:
    """A tilted plane with a box on it and a hole: depth in metres, 0 invalid, on the mm grid."""
    rng = np.random.default_rng(seed)
    v, u = np.indices((h, w))
    d = 1.2 + 0.002 * u + 0.001 * v
    d[h // 4:h // 2, w // 4:w // 2] -= 0.25
    d[rng.random((h, w)) < 0.05] = 0.0
    return (np.round(d * 1000) / 1000).astype(np.float32)
