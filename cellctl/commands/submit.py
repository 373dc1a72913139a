"""cellctl submit FILE.json: send a TaskRequest over zenoh, print the reply and (by default) the result."""
from __future__ import annotations

import json
import sys
import uuid


def add_arguments(p):
    p.add_argument("file", help="TaskRequest JSON ('-' for stdin); request_id is added when missing")
    p.add_argument("--cell", default="sim1", help="cell id (default sim1)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint of the cell (default tcp/127.0.0.1:7447)")
    p.add_argument("--no-wait", action="store_true", help="print the acceptance reply and exit")
    p.add_argument("--timeout", type=float, default=600.0, help="s to wait for the result")


def run(args) -> int:
    from cellctl.bus import BusClient
    try:
        text = sys.stdin.read() if args.file == "-" else open(args.file).read()
        req = json.loads(text)
    except (OSError, json.JSONDecodeError) as e:
        print(f"cellctl submit: cannot read {args.file}: {e}", file=sys.stderr)
        return 2
    if isinstance(req, dict) and "request_id" not in req:
        req["request_id"] = uuid.uuid4().hex
    client = BusClient(args.cell, args.connect or ["tcp/127.0.0.1:7447"])
    try:
        reply = client.submit(req)
        if reply is None:
            print(f"cellctl submit: no reply from cell {args.cell!r}", file=sys.stderr)
            return 1
        if not reply.get("accepted"):
            print(json.dumps(reply))
            return 2
        if args.no_wait:
            print(json.dumps(reply))
            return 0
        res = client.wait_result(reply["task_id"], timeout=args.timeout)
        if res is None:
            print(json.dumps({"task_id": reply["task_id"], "status": "unknown", "error": "timed out waiting"}))
            return 1
        print(json.dumps(res))
        return 0 if res.get("status") == "succeeded" else 1
    finally:
        client.close()
