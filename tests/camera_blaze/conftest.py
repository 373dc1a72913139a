"""Fixtures: simulated blaze cameras (drivers/sim/tof_camera.py) in subprocesses on 127.0.0.3x."""
from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cellctl.procs import child_env

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable

WORLD_YAML = """
sim:
  world:
    floor_z: -0.5
    pallet_center: [0.75, 0.0]
    pallet_size: [0.8, 1.2, 0.144]
    boxes: {size: [0.40, 0.30, 0.25], grid: [2, 2], layers: 2, gap: 0.005}
  camera:
    width: 320
    height: 240
    fx: 260.0
    fy: 260.0
    cx: 159.5
    cy: 119.5
    T_base_camera:
      - [0.0, -1.0, 0.0, 0.75]
      - [-1.0, 0.0, 0.0, 0.0]
      - [0.0, 0.0, -1.0, 1.6]
      - [0.0, 0.0, 0.0, 1.0]
    noise: false
"""


def _aravis_ok() -> bool:
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis  # noqa: F401
        return True
    except (ImportError, ValueError):
        return False


def ensure_address(host: str) -> None:
    """GvFakeCamera binds an address of a local interface: add host/32 to lo if it is missing."""
    from cellctl.drivers.sim.tof_camera import interface_has_address

    if interface_has_address(host):
        return
    if os.geteuid() != 0:
        pytest.skip(f"{host} is not on lo and adding it needs root")
    r = subprocess.run(["ip", "addr", "add", f"{host}/32", "dev", "lo"], capture_output=True, text=True)
    if r.returncode != 0 and "File exists" not in r.stderr:
        pytest.skip(f"cannot add {host} to lo: {r.stderr.strip()}")


class FakeBlaze:
    """A running tof_camera subprocess."""

    def __init__(self, host: str, serial: str, config: Path, extra: list[str]):
        self.host, self.serial, self.config, self.extra = host, serial, config, extra
        self.proc = None

    def start(self, timeout: float = 60.0) -> "FakeBlaze":
        ensure_address(self.host)
        cmd = [PY, "-m", "cellctl.drivers.sim.tof_camera", "--host", self.host, "--serial", self.serial,
               "--config", str(self.config), *self.extra]
        self.proc = subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=REPO)
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.5)
            if r:
                line = self.proc.stdout.readline()
                if line.strip() == "READY":
                    return self
                if line == "" and self.proc.poll() is not None:
                    break
            elif self.proc.poll() is not None:
                break
        err = self.proc.stderr.read() if self.proc.poll() is not None else ""
        self.stop()
        raise RuntimeError(f"fake camera on {self.host} did not get ready: {err}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.proc = None


@pytest.fixture(scope="session")
def world_config(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("blaze") / "cell.yaml"
    p.write_text(WORLD_YAML)
    return p


@pytest.fixture
def fake_blaze(world_config):
    """Factory: fake_blaze(host, serial, *extra_args) -> started FakeBlaze; all stopped at teardown."""
    if not _aravis_ok():
        pytest.skip("Aravis 0.8 GI bindings not available")
    started = []

    def make(host: str, serial: str, *extra: str, config: Path | None = None) -> FakeBlaze:
        f = FakeBlaze(host, serial, config or world_config, list(extra))
        started.append(f)
        return f.start()

    yield make
    for f in started:
        f.stop()


@pytest.fixture(scope="module")
def shared_fake(world_config):
    """One noise-free fake on 127.0.0.31 (serial SIMT31, user id cellcam31) shared by a module's tests."""
    if not _aravis_ok():
        pytest.skip("Aravis 0.8 GI bindings not available")
    f = FakeBlaze("127.0.0.31", "SIMT31", world_config, ["--no-noise", "--user-id", "cellcam31"]).start()
    yield f
    f.stop()
