"""Helpers for the UR tests: a fake UR controller in its own process on this area's loopback addresses (127.0.0.10-29).

A plain module (not conftest.py) so that its names never shadow another area's conftest imports."""
from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass

import pytest

from cellctl.config import URConfig, WorkspaceConfig
from cellctl.drivers.sim.ur_controller import inject
from cellctl.procs import child_env


@dataclass
class FakeUR:
    host: str
    proc: subprocess.Popen
    control_port: int
    world_port: int | None

    def inject(self, op: str, **kw) -> dict:
        return inject(self.host, self.control_port, op, **kw)

    def status(self) -> dict:
        return self.inject("status")["status"]


def start_fake(host: str, model: str = "ur10", extra=()) -> FakeUR:
    proc = subprocess.Popen([sys.executable, "-m", "cellctl.drivers.sim.ur_controller", "--host", host,
                             "--model", model, *extra], env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    ports = {}
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(("WORLD_PORT", "CONTROL_PORT")):
            k, v = line.split()
            ports[k] = int(v)
        if line.strip() == "READY":
            return FakeUR(host, proc, ports["CONTROL_PORT"], ports.get("WORLD_PORT"))
    proc.kill()
    raise RuntimeError(f"fake UR controller on {host} did not start")


def stop_fake(f: FakeUR) -> None:
    f.proc.terminate()
    try:
        f.proc.wait(5)
    except subprocess.TimeoutExpired:
        f.proc.kill()


@pytest.fixture
def fake_factory():
    started = []

    def make(host, model="ur10", extra=()):
        f = start_fake(host, model, extra)
        started.append(f)
        return f
    yield make
    for f in started:
        stop_fake(f)


def ur_config(host: str, **kw) -> URConfig:
    base = dict(type="ur_rtde", host=host, tcp_offset=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], payload_kg=1.0,
                connect_timeout=3.0, reconnect_backoff=[0.2, 2.0, 1.0])
    base.update(kw)
    return URConfig(**base)


WORKSPACE = WorkspaceConfig(min=[-1.3, -1.3, -0.45], max=[1.3, 1.3, 1.2], tool_cone_deg=45.0, cone_axis=[0, 0, -1])
