"""Start the whole cell (`cellctl run`: daemon + simulated UR controller + ToF camera) on loopback."""
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from cellctl.bus import BusClient, free_tcp_port
from cellctl.procs import child_env
from tests_e2e_helpers import ensure_free_ur_host


class Cell:
    def __init__(self, host: str, journal: str, overrides=(), cell_id="e2e"):
        self.host = host
        self.journal = journal
        self.cell_id = cell_id
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.overrides = [f"cell.id={cell_id}", f"bus.listen=[{self.endpoint}]", f"journal.path={journal}",
                          f"sim.ur.host={host}", f"robot.host={host}", f"sim.camera.host={host}",
                          f"cameras.overhead.address={host}", *overrides]
        self.proc = None
        self.client = None

    def start(self, timeout=120):
        ensure_free_ur_host(self.host)
        cmd = [sys.executable, "-m", "cellctl", "run"]
        for o in self.overrides:
            cmd += ["--set", o]
        self.proc = subprocess.Popen(cmd, env=child_env(), start_new_session=True)
        self.client = BusClient(self.cell_id, [self.endpoint])
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.client.status(timeout=1.0)
            if st and st["state"] == "IDLE":
                return self
            if st and st["state"] in ("FAULT", "ESTOP"):
                raise AssertionError(f"cell came up in {st['state']}: {st.get('fault')}")
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited with {self.proc.returncode}")
            time.sleep(0.3)
        raise AssertionError("cell not IDLE in time")

    def world(self):
        from cellctl.drivers.sim.world import WorldClient
        addr = self.client.status()["devices"]["sim"]["world"]
        h, p = addr.rsplit(":", 1)
        return WorldClient(h, int(p))

    def db_rows(self, sql, args=()):
        con = sqlite3.connect(f"file:{self.journal}?mode=ro", uri=True)
        try:
            return con.execute(sql, args).fetchall()
        finally:
            con.close()

    def terminate(self, timeout=40) -> int:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            return -9


@pytest.fixture
def make_cell(tmp_path):
    cells = []

    def make(host, journal=None, overrides=(), cell_id="e2e"):
        c = Cell(host, journal or str(tmp_path / "journal.sqlite"), overrides, cell_id)
        cells.append(c)
        return c
    yield make
    for c in cells:
        c.terminate()
