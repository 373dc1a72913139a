"""cellctl status: print the cell's status (queried over zenoh), or send reset/pause/resume."""
from __future__ import annotations

import json
import sys


def add_arguments(p):
    p.add_argument("--cell", default="sim1", help="cell id (default sim1)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint of the cell (default tcp/127.0.0.1:7447)")
    p.add_argument("--control", choices=["reset", "pause", "resume"], help="send an operator command first")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the cell's answer (default 5)")


def run(args) -> int:
    from cellctl.bus import BusClient
    client = BusClient(args.cell, args.connect or ["tcp/127.0.0.1:7447"])
    try:
        if args.control:
            r = client.control(args.control, timeout=args.timeout)
            print(json.dumps(r), file=sys.stderr)
            if not r or not r.get("ok"):
                return 1
        st = client.status(timeout=args.timeout)
        if st is None:
            print(f"cellctl status: cell {args.cell!r} did not answer", file=sys.stderr)
            return 1
        print(json.dumps(st, indent=2))
        return 0
    finally:
        client.close()
