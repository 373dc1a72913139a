"""Start the simulated cell's devices as child processes (fake UR controller owning the world,
fake ToF camera rendering it) and stop them again. Each child speaks its real protocol on loopback."""
from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from cellctl.config import Config, dump_config, load_config
from cellctl.stopsignal import StopSignal

log = logging.getLogger(__name__)


class SimError(RuntimeError):
    pass


UR_PORTS = (30004, 29999, 30003)     # fixed in ur-rtde: RTDE, dashboard, script


def ur_ports_free(host: str) -> bool:
    """True when the fixed UR ports on ``host`` can be bound (no other fake or robot uses them)."""
    import socket
    for port in UR_PORTS:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
            except OSError:
                return False
    return True


def ensure_loopback_address(host: str) -> None:
    """The fake GigE Vision camera binds an address of a local interface: add host/32 to lo when
    it is a 127.x address that is missing (needs root). Raises SimError when it cannot."""
    from cellctl.drivers.sim.tof_camera import interface_has_address
    if interface_has_address(host):
        return
    if not host.startswith("127.") or os.geteuid() != 0:
        raise SimError(f"{host} is not an address of a local interface (adding it to lo needs root)")
    r = subprocess.run(["ip", "addr", "add", f"{host}/32", "dev", "lo"], capture_output=True, text=True)
    if r.returncode != 0 and "File exists" not in r.stderr:
        raise SimError(f"cannot add {host} to lo: {r.stderr.strip()}")


class _Child:
    def __init__(self, name: str, argv: list[str]):
        self.name = name
        self.argv = argv
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=None, text=True, bufsize=1,
                                     start_new_session=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.info: dict[str, str] = {}
        threading.Thread(target=self._pump, name=f"{name}-stdout", daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            line = line.strip()
            if line:
                self.lines.put(line)
        self.lines.put("\0EOF")

    def wait_ready(self, timeout: float) -> dict[str, str]:
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise SimError(f"{self.name} not ready after {timeout:.0f} s")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if line == "\0EOF":
                raise SimError(f"{self.name} exited during start-up (code {self.proc.wait()})")
            key, _, val = line.partition(" ")
            if key == "READY":
                return self.info
            if key.isupper():
                self.info[key] = val

    def stop(self, timeout: float = 5.0):
        if self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()


class SimCell:
    """The simulated devices of a cell config (its ``sim`` section)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.children: list[_Child] = []
        self.world_address: tuple[str, int] | None = None
        self.ur_control_address: tuple[str, int] | None = None   # fault injection (drivers/sim/ur_controller.inject)
        self._cfg_file: str | None = None

    def start(self, timeout: float = 60.0) -> "SimCell":
        fd, self._cfg_file = tempfile.mkstemp(prefix="cellctl-sim-", suffix=".yaml")
        with os.fdopen(fd, "w") as f:
            f.write(dump_config(self.cfg))
        py = sys.executable
        s = self.cfg.sim
        try:
            ensure_loopback_address(s.camera.host)
            ur = _Child("fake UR controller", [py, "-m", "cellctl.drivers.sim.ur_controller", "--host", s.ur.host,
                                               "--model", s.ur.model, "--config", self._cfg_file,
                                               "--world-port", str(s.ur.world_port)])
            self.children.append(ur)
            info = ur.wait_ready(timeout)
            port = int(info["WORLD_PORT"])
            self.world_address = (s.ur.host, port)
            if "CONTROL_PORT" in info:
                self.ur_control_address = (s.ur.host, int(info["CONTROL_PORT"]))
            cam = _Child("fake ToF camera", [py, "-m", "cellctl.drivers.sim.tof_camera", "--host", s.camera.host,
                                             "--serial", s.camera.serial, "--config", self._cfg_file,
                                             "--world", f"{s.ur.host}:{port}"])
            self.children.append(cam)
            cam.wait_ready(timeout)
        except BaseException:
            self.stop()
            raise
        log.info("simulated cell up: UR on %s, camera %s on %s, world on %s:%d", s.ur.host, s.camera.serial,
                 s.camera.host, *self.world_address)
        return self

    def alive(self) -> dict[str, bool]:
        return {c.name: c.proc.poll() is None for c in self.children}

    def stop(self) -> None:
        for c in reversed(self.children):
            c.stop()
        self.children.clear()
        if self._cfg_file:
            Path(self._cfg_file).unlink(missing_ok=True)
            self._cfg_file = None


def run_cell_foreground(config_path: str | None) -> int:
    """`cellctl sim`: run the simulated devices until interrupted."""
    from cellctl.config import ConfigError
    try:
        cfg = load_config(config_path)
    except ConfigError as e:
        for m in e.messages:
            print(m, file=sys.stderr)
        return 2
    cell = SimCell(cfg).start()
    print(f"simulated cell running; world server on {cell.world_address[0]}:{cell.world_address[1]}", flush=True)
    stop = StopSignal()
    try:
        while not stop.wait(1.0):
            if not all(cell.alive().values()):
                print(f"a simulated device exited: {cell.alive()}", file=sys.stderr)
                return 1
    finally:
        cell.stop()
    return 0
