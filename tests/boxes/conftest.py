"""Shared helpers for the box-detection tests: the synthetic pallet generator and the real data."""
import contextlib
import importlib.util
import io
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"


def _load_synth():
    spec = importlib.util.spec_from_file_location("synth_pallet", REPO / "bench" / "synth_pallet.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["synth_pallet"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def synth():
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    return _load_synth()


def stack_meshes(synth, stack, T_pallet=None):
    """A 12 m floor 1 cm under the pallet, the EUR pallet at ``T_pallet`` (identity by default)
    and the cartons of ``stack`` (``synth.make_stack``'s (T, size, turned) list) as meshes."""
    import numpy as np

    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((12.0, 12.0, 0.02), floor)]
    meshes += synth._pallet_meshes(np.eye(4) if T_pallet is None else T_pallet)
    return meshes + [synth._box_mesh(sz, T) for T, sz, _ in stack]


def assert_nothing_false(dets, stack, tol):
    """Every detection is one of the cartons of ``stack`` (centre within ``tol`` m), none twice."""
    import numpy as np

    boxes = [T for T, _, _ in stack]
    hit = []
    for d in dets:
        e = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for T in boxes]
        k = int(np.argmin(e))
        assert e[k] < tol, f"false box at {np.round(d.T[:3, 3], 3)}"
        hit.append(k)
    assert len(hit) == len(set(hit))


def data_dir(name):
    p = DATA / name
    if not p.is_dir():
        pytest.skip(f"real data {p} not present (tests read ../shared/data relative to the repo root)")
    return p


def cli(*args):
    """`cellctl detect-boxes ARGS` through cellctl.cli.main in this process (faster than a fresh
    process) -> (exit code, stdout, stderr)."""
    from cellctl.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(["detect-boxes", *map(str, args)])
        except SystemExit as e:
            rc = e.code
    return rc, out.getvalue(), err.getvalue()
