"""zenoh session and key expressions of the cell (no logic: handlers come from the daemon)."""
from __future__ import annotations

import json
import logging
import socket
import threading
import time
from typing import Callable

import zenoh

from cellctl import messages

log = logging.getLogger(__name__)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port (zenoh does not accept port 0 in endpoints)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def zenoh_config(mode: str, listen: list[str], connect: list[str], multicast: bool = False) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def _payload(q) -> bytes | None:
    p = q.payload
    return None if p is None else p.to_bytes()


class Bus:
    """The daemon side: queryables for task / cancel / result / status / control, the status and
    result publishers, and the liveliness token."""

    def __init__(self, bus_cfg, cell_id: str):
        self.cfg = bus_cfg
        self.cell_id = cell_id
        self.keys = messages.keys(cell_id)
        self.session: zenoh.Session | None = None
        self._decl: list = []
        self._status_pub = None

    def open(self) -> None:
        self.session = zenoh.open(zenoh_config(self.cfg.mode, self.cfg.listen, self.cfg.connect,
                                               self.cfg.multicast_scouting))
        self._status_pub = self.session.declare_publisher(self.keys["status"])
        self._decl.append(self._status_pub)

    def _queryable(self, key: str, handler: Callable[[str, bytes | None], dict | None]) -> None:
        def cb(q):
            try:
                reply = handler(str(q.key_expr), _payload(q))
            except Exception as e:   # never leave a query unanswered
                log.exception("handler for %s failed", key)
                reply = {"error": f"internal error: {e}"}
            if reply is not None:
                q.reply(q.key_expr, messages.encode(reply))
        self._decl.append(self.session.declare_queryable(key, cb))

    def serve(self, *, task, cancel, result, status, control) -> None:
        """Install the handlers. Each gets (key, payload bytes or None) and returns a reply dict
        (None: no reply, e.g. a result not known yet)."""
        self._queryable(self.keys["task"], task)
        self._queryable(self.keys["cancel"], cancel)
        self._queryable(self.keys["result"], result)
        self._queryable(self.keys["status"], status)
        self._queryable(self.keys["control"], control)
        self._decl.append(self.session.liveliness().declare_token(self.keys["alive"]))

    def publish_status(self, status: dict) -> None:
        if self._status_pub is not None:
            self._status_pub.put(messages.encode(status))

    def publish_result(self, task_id: str, result: dict) -> None:
        if self.session is not None:
            self.session.put(messages.result_key(self.cell_id, task_id), messages.encode(result))

    def close(self) -> None:
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except Exception:
                pass
        self._decl.clear()
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None


class BusClient:
    """The WMS side: submit tasks, read status and results, cancel."""

    def __init__(self, cell_id: str, connect: list[str], mode: str = "peer"):
        self.cell_id = cell_id
        self.keys = messages.keys(cell_id)
        self.session = zenoh.open(zenoh_config(mode, [], connect))

    def _get_one(self, key: str, payload: bytes | None = None, timeout: float = 5.0) -> dict | None:
        kw = {"timeout": timeout}
        if payload is not None:
            kw["payload"] = payload
        for reply in self.session.get(key, **kw):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def wait_alive(self, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for r in self.session.liveliness().get(self.keys["alive"], timeout=1.0):
                if r.ok is not None:
                    return True
            time.sleep(0.2)
        return False

    def submit(self, request: dict | bytes, timeout: float = 10.0) -> dict | None:
        raw = request if isinstance(request, bytes) else json.dumps(request).encode()
        return self._get_one(self.keys["task"], raw, timeout)

    def status(self, timeout: float = 5.0) -> dict | None:
        return self._get_one(self.keys["status"], None, timeout)

    def result(self, task_id: str, timeout: float = 5.0) -> dict | None:
        return self._get_one(messages.result_key(self.cell_id, task_id), None, timeout)

    def cancel(self, task_id: str, timeout: float = 5.0) -> dict | None:
        return self._get_one(messages.cancel_key(self.cell_id, task_id), b"{}", timeout)

    def control(self, command: str, timeout: float = 10.0) -> dict | None:
        return self._get_one(self.keys["control"], json.dumps({"command": command}).encode(), timeout)

    def wait_result(self, task_id: str, timeout: float = 300.0, on_status=None) -> dict | None:
        """Wait for the task's result: subscribe to its result key, and query it (late readers)."""
        got: dict = {}
        ev = threading.Event()

        def on_sample(s):
            got["r"] = json.loads(s.payload.to_bytes())
            ev.set()
        sub = self.session.declare_subscriber(messages.result_key(self.cell_id, task_id), on_sample)
        status_sub = None
        if on_status is not None:
            status_sub = self.session.declare_subscriber(self.keys["status"],
                                                         lambda s: on_status(json.loads(s.payload.to_bytes())))
        try:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                r = self.result(task_id, timeout=2.0)
                if r is not None and r.get("status") in ("succeeded", "failed", "cancelled"):
                    return r
                if ev.wait(min(2.0, max(0.0, end - time.monotonic()))):
                    return got["r"]
            return None
        finally:
            sub.undeclare()
            if status_sub is not None:
                status_sub.undeclare()

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass
