"""Camera benchmark: depth -> points + confidence filter per frame (640x480, 1280x1024) for the
blaze driver's conversion vs the plain kernel conversion, and optionally frames/s and capture
latency from the simulated blaze over loopback (--stream, needs root for the extra address).

Usage: .venv/bin/python bench/cameras.py [--repeat 30] [--stream] [--host 127.0.0.38]
The structured-light / GenTL figures are in bench/sl_cameras.py.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _blaze(width, height, min_conf):
    from cellctl.config import BlazeAravisConfig
    from cellctl.drivers.camera.blaze_aravis import BlazeCamera
    from cellctl.frame import Intrinsics
    cam = BlazeCamera("bench", BlazeAravisConfig(type="blaze_aravis", address="127.0.0.1", min_confidence=min_conf))
    cam._intr = Intrinsics(width, height, 0.8 * width, 0.8 * width, (width - 1) / 2, (height - 1) / 2)
    cam._scale_mm, cam._offset_mm, cam._invalid_value = 0.125, 0.0, 0.0
    cam._info = {"serial": "BENCH"}
    return cam


def bench_conversion(repeat: int) -> list[tuple]:
    from cellctl.drivers.camera import aravis_common as ac
    from cellctl.frame import depth_to_points
    rows = []
    rng = np.random.default_rng(0)
    for w, h in ((640, 480), (1280, 1024)):
        raw = rng.integers(8000, 24000, size=(h, w), dtype=np.uint16)   # 1.0 - 3.0 m at 0.125 mm
        raw[rng.random((h, w)) < 0.05] = 0                               # dropouts
        conf = rng.integers(0, 4000, size=(h, w), dtype=np.uint16)
        cam = _blaze(w, h, 500)
        pf = ac.aravis().PIXEL_FORMAT_MONO_16 if hasattr(ac.aravis(), "PIXEL_FORMAT_MONO_16") else 0x01100007
        parts = {"range": (raw.astype(np.float32), pf, 1, 1), "confidence": (conf, pf, 1, 1)}
        cam._to_frame(parts)                      # warm-up (caches the ray grid)
        t_ours, c_ours = [], []
        for _ in range(repeat):
            p = {"range": (raw.astype(np.float32), pf, 1, 1), "confidence": (conf, pf, 1, 1)}
            t0, c0 = time.perf_counter(), time.thread_time()
            f = cam._to_frame(p)
            t_ours.append((time.perf_counter() - t0) * 1000)
            c_ours.append((time.thread_time() - c0) * 1000)
        t_base, c_base = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.thread_time()
            d = raw.astype(np.float32) * np.float32(0.000125)
            d[conf < 500] = 0
            pts = depth_to_points(d, cam._intr)
            t_base.append((time.perf_counter() - t0) * 1000)
            c_base.append((time.thread_time() - c0) * 1000)
        assert len(pts) == len(f.points)
        rows.append((f"{w}x{h}", statistics.median(t_ours), statistics.median(t_base),
                     statistics.median(c_ours), statistics.median(c_base)))
    return rows


def bench_stream(host: str, count: int) -> dict:
    from cellctl.config import BlazeAravisConfig
    from cellctl.drivers.camera.blaze_aravis import BlazeCamera
    from cellctl.simcell import ensure_loopback_address
    ensure_loopback_address(host)
    fake = subprocess.Popen([sys.executable, "-m", "cellctl.drivers.sim.tof_camera", "--host", host, "--serial",
                             "BENCH01"], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        for line in fake.stdout:
            if line.strip() == "READY":
                break
        cam = BlazeCamera("bench", BlazeAravisConfig(type="blaze_aravis", address=host, packet_size=8000))
        cam.configure()
        cam.activate()
        cam.capture(timeout=10)
        lat = []
        t0 = time.perf_counter()
        for _ in range(count):
            t1 = time.perf_counter()
            cam.capture(timeout=10)
            lat.append((time.perf_counter() - t1) * 1000)
        fps = count / (time.perf_counter() - t0)
        cam.shutdown()
        return {"fps": fps, "latency_p50_ms": statistics.median(lat), "latency_max_ms": max(lat)}
    finally:
        fake.terminate()
        fake.wait(10)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--stream", action="store_true", help="also stream from the simulated blaze")
    ap.add_argument("--host", default="127.0.0.38")
    ap.add_argument("--count", type=int, default=10)
    args = ap.parse_args(argv)
    print("depth -> points + confidence filter, median ms per frame (wall and this thread's CPU time;")
    print(f"the CPU figure is the one to read on a shared machine; load average {os.getloadavg()[0]:.1f})")
    print(f"{'frame':>10} {'driver':>8} {'baseline':>9} {'ratio':>6} {'drv cpu':>8} {'base cpu':>9}   (target 640x480 <= 5 ms)")
    for name, ours, base, cours, cbase in bench_conversion(args.repeat):
        print(f"{name:>10} {ours:8.2f} {base:9.2f} {ours / base:6.2f} {cours:8.2f} {cbase:9.2f}")
    if args.stream:
        s = bench_stream(args.host, args.count)
        print(f"simulated blaze over loopback (640x480, 3 components, noise on): {s['fps']:.1f} frames/s, "
              f"capture latency p50 {s['latency_p50_ms']:.0f} ms, max {s['latency_max_ms']:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
