"""Several simulated blaze cameras at once, each in its own network namespace view: the whole
exchange runs inside `unshare -n` (root), where 127.0.0.2 and 127.0.0.3 are private to the test."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from cellctl.config import load_config
from cellctl.drivers.sim.world import World
from cellctl.frame import Intrinsics

SCRIPT = r"""
import json, subprocess, sys
import numpy as np
subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
for h in ("127.0.0.2", "127.0.0.3"):
    subprocess.run(["ip", "addr", "add", h + "/32", "dev", "lo"], check=True)
from cellctl.config import BlazeAravisConfig
from cellctl.drivers.camera.blaze_aravis import BlazeCamera
from cellctl.procs import child_env
cfg_file = sys.argv[1]
fakes = []
for h, s in (("127.0.0.2", "NSCAM2"), ("127.0.0.3", "NSCAM3")):
    p = subprocess.Popen([sys.executable, "-m", "cellctl.drivers.sim.tof_camera", "--host", h, "--serial", s,
                          "--config", cfg_file, "--no-noise"], env=child_env(), stdout=subprocess.PIPE, text=True)
    fakes.append(p)
try:
    for p in fakes:
        assert p.stdout.readline().strip() == "READY"
    out = {}
    cams = [BlazeCamera(s, BlazeAravisConfig(type="blaze_aravis", serial=s, components=["range"], timeout=5))
            for s in ("NSCAM2", "NSCAM3")]
    for c in cams:
        c.configure()
    for c in cams:
        f = c.capture(timeout=5)
        out[c.name] = {"address": c.status()["address"], "depth": f.depth.tolist()}
    for c in cams:
        c.shutdown()
    print(json.dumps(out))
finally:
    for p in fakes:
        p.terminate()
    for p in fakes:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
            raise SystemExit("a fake camera did not stop within 10 s of SIGTERM")
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None, reason="needs root and unshare(1)")
def test_two_cameras_in_a_network_namespace(world_config):
    try:
        import gi
        gi.require_version("Aravis", "0.8")
    except (ImportError, ValueError):
        pytest.skip("Aravis 0.8 GI bindings not available")
    r = subprocess.run(["unshare", "-n", sys.executable, "-c", SCRIPT, str(world_config)],
                       capture_output=True, text=True, timeout=120)
    if r.returncode != 0 and "unshare failed" in r.stderr:
        pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    cfg = load_config(world_config)
    sc = cfg.sim.camera
    truth, _ = World.from_config(cfg.sim.world).render_depth(
        np.asarray(sc.T_base_camera), Intrinsics(sc.width, sc.height, sc.fx, sc.fy, sc.cx, sc.cy))
    assert {v["address"] for v in out.values()} == {"127.0.0.2", "127.0.0.3"}
    for v in out.values():
        d = np.asarray(v["depth"], np.float32)
        both = (d > 0) & (truth > 0)
        assert both.mean() > 0.99 and np.abs(d[both] - truth[both]).max() < 0.001
