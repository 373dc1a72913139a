"""Benchmark: structured-light / replay camera paths — frames/s and capture latency from the simulated
GenICam 3D camera over loopback, Coord3D -> Frame conversion cost, replay and capture file costs.

Run:  .venv/bin/python bench/sl_cameras.py [--host 127.0.0.52] [--frames 30]
Prints figures and ratios against a baseline measured in the same process; never fails on time.
"""
from __future__ import annotations

import argparse
import json
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _ensure_address(host: str) -> bool:
    have = subprocess.run(["ip", "-o", "-4", "addr", "show", "dev", "lo"], capture_output=True, text=True).stdout
    if f" {host}/" in have:
        return True
    r = subprocess.run(["ip", "addr", "add", f"{host}/32", "dev", "lo"], capture_output=True, text=True)
    return r.returncode == 0


def _start_fake(host: str, w: int, h: int, fps: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "cellctl.drivers.sim.sl_camera", "--host", host, "--serial", "BENCH",
                          "--width", str(w), "--height", str(h), "--fx", str(0.9 * w), "--frame-rate", str(fps),
                          "--max-depth-m", "2.0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        r, _, _ = select.select([p.stdout], [], [], 0.5)
        if r and '"ready"' in p.stdout.readline():
            return p
        if p.poll() is not None:
            break
    p.kill()
    raise RuntimeError("simulated camera did not start")


def _stats(xs) -> str:
    a = np.asarray(xs) * 1000
    return f"median {np.median(a):7.2f} ms  p95 {np.percentile(a, 95):7.2f} ms"


def bench_stream(host: str, n: int) -> None:
    from cellctl.config import GenICam3DConfig
    from cellctl.drivers import make_camera

    print("== GenICam 3D over loopback (simulated SL camera, 640x480, fake streaming at 30 frames/s)")
    fake = _start_fake(host, 640, 480, 30.0)
    try:
        rates = {}
        for pf, pkt in (("Coord3D_ABC32f", None), ("Coord3D_ABC32f", 8000), ("Coord3D_C16", None), ("Coord3D_C16", 8000)):
            cam = make_camera("b", GenICam3DConfig(type="genicam3d_aravis", address=host, pixel_format=pf, packet_size=pkt))
            cam.configure()
            cam.activate()
            cam.capture(timeout=5.0)
            lat, t0 = [], time.perf_counter()
            for _ in range(n):
                t = time.perf_counter()
                cam.capture(timeout=5.0)
                lat.append(time.perf_counter() - t)
            fps = n / (time.perf_counter() - t0)
            st = cam.status()
            cam.shutdown()
            key = f"{pf} packet {pkt or 'default'}"
            rates[key] = fps
            print(f"  {key:34s} {fps:6.1f} frames/s  capture {_stats(lat)}  "
                  f"missing packets {st.get('missing_packets', 0)} incomplete {st['incomplete_buffers']}")
        base = rates["Coord3D_ABC32f packet default"]
        for k, v in rates.items():
            print(f"  ratio {k:34s} {v / base:5.2f} x  (baseline ABC32f, default packet size)")
    finally:
        fake.terminate()
        fake.wait(10)


def bench_convert(reps: int = 30) -> None:
    from cellctl.drivers.camera.structured_light import Scan3d, assemble_frame, decode_part
    from cellctl.frame import Intrinsics

    print("== Coord3D -> Frame conversion (decode + scale + invalid mask + points)")
    for w, h in ((640, 480), (1280, 1024)):
        intr = Intrinsics(w, h, 0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2)
        rng = np.random.default_rng(0)
        z = rng.uniform(800, 2000, (h, w)).astype(np.float32)
        z[rng.random((h, w)) < 0.2] = 0
        v, u = np.indices((h, w), dtype=np.float32)
        abc = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], -1).astype("<f4").tobytes()
        c16 = np.round(z * 10).astype("<u2").tobytes()
        s32 = Scan3d(invalid_value=0.0)
        s16 = Scan3d(scale=[1, 1, 0.1], invalid_value=0.0)
        cases = {
            "baseline: frombuffer+copy ABC32f": lambda: np.frombuffer(abc, "<f4").copy(),
            "Coord3D_ABC32f": lambda: assemble_frame([("Coord3D_ABC32f", decode_part(abc, "Coord3D_ABC32f", w, h))],
                                                     s32, camera_id="b", stamp=0.0, intrinsics=intr,
                                                     max_invalid_fraction=1.0),
            "Coord3D_C16 (+ depth_to_points)": lambda: assemble_frame(
                [("Coord3D_C16", decode_part(c16, "Coord3D_C16", w, h))], s16, camera_id="b", stamp=0.0,
                intrinsics=intr, max_invalid_fraction=1.0),
        }
        base = None
        for name, fn in cases.items():
            fn()
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
            best, med = min(ts), float(np.median(ts))
            base = base or best
            print(f"  {w}x{h} {name:34s} best {best * 1000:7.2f} ms  median {med * 1000:7.2f} ms  "
                  f"({best / base:5.1f} x baseline, best of {reps})")


def bench_files(reps: int = 5) -> None:
    from cellctl.config import ReplayConfig
    from cellctl.drivers import make_camera
    from cellctl.frame import Frame, Intrinsics, depth_to_points
    from cellctl.frameio import save_frame, write_intrinsics

    print("== capture files and replay (640x480 depth PNG + intensity PNG + PLY)")
    intr = Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)
    rng = np.random.default_rng(1)
    depth = np.round(rng.uniform(0.8, 2.0, (480, 640)), 3).astype(np.float32)
    f = Frame(points=depth_to_points(depth, intr), stamp=0.0, camera_id="b", intrinsics=intr, depth=depth,
              intensity=rng.integers(0, 255, (480, 640), dtype=np.uint8))
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        for i in range(reps):
            save_frame(Path(d), i, f)
        t_save = (time.perf_counter() - t0) / reps
        t0 = time.perf_counter()
        for i in range(reps):
            save_frame(Path(d), reps + i, f, ply=False)
        t_save_noply = (time.perf_counter() - t0) / reps
        write_intrinsics(Path(d) / "intrinsics.json", intr)
        cam = make_camera("r", ReplayConfig(type="replay", path=d))
        cam.configure()
        cam.activate()
        t0 = time.perf_counter()
        for _ in range(reps):
            cam.capture()
        t_replay = (time.perf_counter() - t0) / reps
    print(f"  save frame with PLY     {t_save * 1000:7.1f} ms")
    print(f"  save frame without PLY  {t_save_noply * 1000:7.1f} ms  ({t_save / t_save_noply:4.1f} x cheaper than with PLY)")
    print(f"  replay one frame        {t_replay * 1000:7.1f} ms  (frames carry their PLY)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.52", help="loopback address for the simulated camera")
    p.add_argument("--frames", type=int, default=30)
    a = p.parse_args()
    try:
        import open3d as o3d
        o3d.utility.set_max_threads(1)
    except ImportError:
        pass
    bench_convert()
    bench_files()
    if _ensure_address(a.host):
        bench_stream(a.host, a.frames)
    else:
        print(f"== GenICam 3D stream skipped: cannot put {a.host} on lo")
    print(json.dumps({"done": True}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
