"""The simulated-cell demo (`make demo`): start the daemon on the embedded config (it starts the
simulated UR controller and ToF camera), act as a WMS over zenoh, depalletize every box, report.

Ends with: ``picked N/M boxes, pick error p95 X mm, cycle Y s/box``; exit 0 when all were picked.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from cellctl.bus import BusClient, free_tcp_port
from cellctl.config import load_config
from cellctl.simcell import ur_ports_free

def _free(host: str) -> bool:
    """The UR ports and the GigE Vision control port (UDP 3956) are free on ``host``."""
    if not ur_ports_free(host):
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
        try:
            u.bind((host, 3956))
        except OSError:
            return False
    return True


def pick_host(preferred: str) -> str:
    """The configured loopback address, or another free 127.0.0.x when another cell uses it."""
    for host in [preferred] + [f"127.0.0.{i}" for i in range(70, 90)]:
        if _free(host):
            return host
    raise SystemExit("demo: no free loopback address for the simulated UR controller and camera")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cellctl.demo", description=__doc__)
    ap.add_argument("--config", help="cell config (default: the embedded config/sim.yaml)")
    ap.add_argument("--count", type=int, default=None, help="boxes to pick (default: every box)")
    ap.add_argument("--timeout", type=float, default=170.0, help="s to wait for the task")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override KEY=VALUE")
    ap.add_argument("--quiet", action="store_true", help="daemon logs to a file instead of stderr")
    args = ap.parse_args(argv)
    t_start = time.monotonic()

    cfg = load_config(args.config, args.overrides)
    host = pick_host(cfg.sim.ur.host)
    port = free_tcp_port()
    run_dir = Path("var") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    run_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides = [*args.overrides, f"bus.listen=[{endpoint}]", f"journal.path={(run_dir / 'journal.sqlite').resolve()}"]
    if host != cfg.sim.ur.host:
        overrides += [f"sim.ur.host={host}", f"robot.host={host}", f"sim.camera.host={host}"]
        for name, cam in cfg.cameras.items():
            if cam.type == "blaze_aravis":
                overrides.append(f"cameras.{name}.address={host}")
    cmd = [sys.executable, "-m", "cellctl", "run", *(["--config", args.config] if args.config else [])]
    for o in overrides:
        cmd += ["--set", o]
    log_path = run_dir / "daemon.log"
    log_f = open(log_path, "w") if args.quiet else None
    print(f"demo: starting the cell daemon (simulated UR on {host}, zenoh {endpoint}); logs: "
          f"{log_path if args.quiet else 'stderr'}", flush=True)
    daemon = subprocess.Popen(cmd, stdout=log_f or sys.stderr, stderr=subprocess.STDOUT if log_f else None,
                              start_new_session=True)
    client = None
    ok = False
    try:
        client = BusClient(cfg.cell.id, [endpoint])
        if not client.wait_alive(90):
            print("demo: the daemon did not come up", file=sys.stderr)
            return 1
        st = None
        end = time.monotonic() + 90
        while time.monotonic() < end:
            st = client.status(timeout=2.0)
            if st and st["state"] in ("IDLE", "FAULT", "ESTOP"):
                break
            if daemon.poll() is not None:
                print(f"demo: the daemon exited with code {daemon.returncode}", file=sys.stderr)
                return 1
            time.sleep(0.3)
        if not st or st["state"] != "IDLE":
            print(f"demo: cell not ready: {st and st['state']} {st and st.get('fault')}", file=sys.stderr)
            return 1
        world_addr = st["devices"].get("sim", {}).get("world")
        from cellctl.drivers.sim.world import WorldClient
        wh, wp = world_addr.rsplit(":", 1)
        world = WorldClient(wh, int(wp))
        boxes0 = world.snapshot()["boxes"]
        total = len([b for b in boxes0 if b["state"] == "pallet"])
        size = cfg.sim.world.boxes.size
        print(f"demo: cell {cfg.cell.id} IDLE after {time.monotonic() - t_start:.1f} s; "
              f"{total} boxes of {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f} m on the pallet", flush=True)
        req = {"schema": 1, "type": "depalletize", "params": {"box_size": list(size)},
               "request_id": f"demo-{uuid.uuid4().hex[:8]}"}
        if args.count:
            req["params"]["count"] = args.count
        reply = client.submit(req)
        print(f"demo: WMS -> cellctl/{cfg.cell.id}/task: {json.dumps(req)}\n      reply: {json.dumps(reply)}", flush=True)
        if not reply or not reply.get("accepted"):
            return 1
        t_task = time.monotonic()
        seen = {"n": 0}

        def on_status(s):
            cur = s.get("task") or {}
            if cur.get("items", 0) > seen["n"]:
                seen["n"] = cur["items"]
                print(f"demo: picked box {seen['n']} ({time.monotonic() - t_task:.1f} s)", flush=True)
        res = client.wait_result(reply["task_id"], timeout=args.timeout, on_status=on_status)
        task_s = time.monotonic() - t_task
        if res is None:
            print("demo: no result before the timeout", file=sys.stderr)
            return 1
        events = world.events()
        snap = world.snapshot()
        world.close()
        placed = len([b for b in snap["boxes"] if b["state"] == "placed"])
        grasps = [e for e in events if e["ok"]]
        errs = np.array([e["error_mm"] for e in grasps]) if grasps else np.array([np.nan])
        print(f"demo: task {res['task_id']} {res['status']}" + (f": {res['error']}" if res.get("error") else ""))
        for it in res.get("items", []):
            T = np.asarray(it["T_base_box"])
            print(f"  box {it['index']:2d}: centre [{T[0, 3]:+.3f} {T[1, 3]:+.3f} {T[2, 3]:+.3f}] m, "
                  f"score {it['score']:.2f}, cycle {it['cycle_s']:.1f} s")
        failed = [e for e in events if not e["ok"]]
        if failed:
            print(f"  failed grasps: {len(failed)} ({', '.join(e['reason'] for e in failed)})")
        n = placed
        p95 = float(np.percentile(errs, 95)) if grasps else float("nan")
        cycle = task_s / n if n else float("nan")
        print(f"picked {n}/{total} boxes, pick error p95 {p95:.1f} mm, cycle {cycle:.1f} s/box", flush=True)
        ok = n == total and res["status"] == "succeeded"
    finally:
        if client is not None:
            client.close()
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            try:
                rc = daemon.wait(30)
                if rc != 0:
                    print(f"demo: daemon exited with {rc} after SIGTERM", file=sys.stderr)
                    ok = False
            except subprocess.TimeoutExpired:
                os.killpg(daemon.pid, signal.SIGKILL)
                ok = False
        if log_f:
            log_f.close()
    print(f"demo: total {time.monotonic() - t_start:.1f} s", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
