"""Helpers for the camera driver tests (replay, capture, Xtion, structured light): imported as
``cam_helpers`` (a unique name: every test folder has its own conftest)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cellctl.procs import child_env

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


def synthetic_depth(h=48, w=64, seed=0) -> np.ndarray:
    """A tilted plane with a box on it and a hole: depth in metres, 0 invalid, on the mm grid."""
    rng = np.random.default_rng(seed)
    v, u = np.indices((h, w))
    d = 1.2 + 0.002 * u + 0.001 * v
    d[h // 4:h // 2, w // 4:w // 2] -= 0.25
    d[rng.random((h, w)) < 0.05] = 0.0
    return (np.round(d * 1000) / 1000).astype(np.float32)


def started_camera(name: str, cfg):
    """A camera built from ``cfg`` through the driver registry, configured and activated (shut
    down again when activation fails, so that the device is free for the next test)."""
    from cellctl.drivers import make_camera

    cam = make_camera(name, cfg)
    cam.configure()
    try:
        cam.activate()
    except Exception:
        cam.shutdown()
        raise
    return cam


def capture_then_shutdown(cam, n: int = 1, *, timeout: float = 5.0):
    """``n`` frames from an active camera (``timeout`` s each), then its status; the camera is shut
    down in any case. Returns (frames, status)."""
    try:
        frames = [cam.capture(timeout=timeout) for _ in range(n)]
        return frames, cam.status()
    finally:
        cam.shutdown()


def loopback_address(host: str) -> str:
    """Make sure ``host`` (one of this area's 127.0.0.50-69) is an address of lo, so that Aravis'
    fake camera can bind its GVCP port there; skip when it cannot be added (no CAP_NET_ADMIN)."""
    import shutil
    import subprocess

    ip = shutil.which("ip")
    if ip is None:
        pytest.skip("the `ip` tool is missing: cannot put a loopback address for the GigE Vision fake")
    have = subprocess.run([ip, "-o", "-4", "addr", "show", "dev", "lo"], capture_output=True, text=True).stdout
    if f" {host}/" not in have:
        r = subprocess.run([ip, "addr", "add", f"{host}/32", "dev", "lo"], capture_output=True, text=True)
        if r.returncode != 0 and "File exists" not in r.stderr:
            pytest.skip(f"cannot add {host} to lo for the GigE Vision fake: {r.stderr.strip()}")
    return host


class FakeProcess:
    """A simulated device in its own process; ready when it prints a line with ``ready_marker``."""

    def __init__(self, argv: list[str], ready_timeout: float = 60.0, ready_marker: str = '"ready"'):
        import select
        import subprocess
        import sys
        import time

        self.argv = argv
        self.proc = subprocess.Popen([sys.executable, *argv], env=child_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE,
                                     text=True)
        deadline = time.monotonic() + ready_timeout
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.5)
            if r:
                line = self.proc.stdout.readline()
                if not line:
                    break
                if ready_marker in line:
                    self.info = json.loads(line) if line.lstrip().startswith("{") else {}
                    return
            elif self.proc.poll() is not None:
                break
        err = self.proc.stderr.read() if self.proc.poll() is not None else ""
        self.stop()
        raise RuntimeError(f"fake did not start: {' '.join(argv)}\n{err}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except Exception:
                self.proc.kill()
                self.proc.wait(5)
