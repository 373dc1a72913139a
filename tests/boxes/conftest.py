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
