"""Robotiq 2F-85 gripper over Modbus RTU (pymodbus + pyserial): activation, grip with
position / speed / force, object detection (gOBJ) and faults (gFLT).

The port is a serial device (``/dev/ttyUSB0``, a pty) or any pyserial URL such as
``socket://host:port`` (the RTU byte stream over TCP, e.g. through a serial-to-Ethernet bridge).
"""
from __future__ import annotations

import logging
import os
import threading
import time

from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient
from pymodbus.exceptions import ModbusException

from cellctl.config import RobotiqConfig
from cellctl.drivers.base import GripResult
from cellctl.errors import DeviceFault, DeviceUnavailable, MotionRefused

log = logging.getLogger(__name__)

OUTPUT_ADDR = 0x03E8
INPUT_ADDR = 0x07D0
STROKE_M = 0.085
CLOSED_POS = 230                 # position count at which the fingers meet (nominal)
FORCE_MIN_N, FORCE_MAX_N = 20.0, 235.0

# gOBJ
OBJ_MOVING, OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING, OBJ_AT_POSITION = 0, 1, 2, 3
# gFLT
FAULTS = {
    0x05: "action delayed: activation must complete first",
    0x07: "the activation bit must be set before an action",
    0x08: "maximum operating temperature exceeded, wait for cool-down",
    0x09: "no communication during at least 1 s",
    0x0A: "under minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal fault, contact support",
    0x0D: "activation fault, check for obstructions",
    0x0E: "overcurrent triggered",
    0x0F: "automatic release completed",
}
MINOR_FAULTS = {0x05}


class RobotiqFault(DeviceFault):
    """The gripper reports fault ``code`` (gFLT)."""

    def __init__(self, name: str, code: int):
        self.code = code
        super().__init__(f"{name}: gripper fault 0x{code:02X}: {FAULTS.get(code, 'unknown fault')}")


class RobotiqGripper:
    """Robotiq 2F-85 implementing the Gripper protocol.

    ``grip(force=N)`` takes the grip force in newtons (20..235 N; the config's 0..255 ``force``
    when None); ``open()`` opens fully. Both block until the fingers stop (``cfg.timeout`` s).
    """

    def __init__(self, name: str, cfg: RobotiqConfig, **_):
        self.name = name
        self.cfg = cfg
        self._client: ModbusSerialClient | None = None
        self._lock = threading.RLock()
        self._last: dict = {}
        self._shut = False

    # ------------------------------------------------------------ wire
    def _check_port(self):
        port = self.cfg.port
        if "://" in port:
            return
        if not os.path.exists(port):
            raise DeviceUnavailable(f"{self.name}: serial device {port} does not exist")

    def _cli(self) -> ModbusSerialClient:
        if self._client is None:
            raise DeviceUnavailable(f"{self.name}: not connected (configure() first)")
        return self._client

    def _call(self, what: str, fn, *args, **kw):
        with self._lock:
            cli = self._cli()
            try:
                rr = fn(cli, *args, device_id=self.cfg.device_id, **kw)
            except ModbusException as e:
                self._close()
                raise DeviceUnavailable(f"{self.name}: {what}: no valid reply from the gripper ({e})") from None
            except OSError as e:
                self._close()
                raise DeviceUnavailable(f"{self.name}: {what}: serial line error: {e}") from None
            if rr.isError():
                raise DeviceFault(f"{self.name}: {what}: Modbus exception {getattr(rr, 'exception_code', '?')}")
            return rr

    def _write(self, action: int, pos: int = 0, speed: int = 0, force: int = 0) -> None:
        words = [(action & 0xFF) << 8, pos & 0xFF, ((speed & 0xFF) << 8) | (force & 0xFF)]
        self._call("write request", ModbusSerialClient.write_registers, OUTPUT_ADDR, words)

    def read_status(self) -> dict:
        """Decoded gripper status: gACT, gGTO, gSTA, gOBJ, gFLT, gPR, gPO (0..255), gCU."""
        rr = self._call("read status", ModbusSerialClient.read_holding_registers, INPUT_ADDR, count=3)
        r = rr.registers
        if len(r) != 3:
            raise DeviceFault(f"{self.name}: status read returned {len(r)} registers, expected 3")
        status = r[0] >> 8
        st = {"gACT": status & 1, "gGTO": (status >> 3) & 1, "gSTA": (status >> 4) & 3,
              "gOBJ": (status >> 6) & 3, "gFLT": (r[1] >> 8) & 0xFF, "gPR": r[1] & 0xFF,
              "gPO": (r[2] >> 8) & 0xFF, "gCU": r[2] & 0xFF}
        self._last = st
        return st

    def _check_fault(self, st: dict, *, activating: bool = False):
        code = st["gFLT"]
        if code == 0 or (activating and code in MINOR_FAULTS):
            return
        if code in MINOR_FAULTS:
            raise DeviceUnavailable(f"{self.name}: gripper fault 0x{code:02X}: {FAULTS[code]}")
        raise RobotiqFault(self.name, code)

    def _close(self):
        if self._client is not None:
            try:
                self._client.close()
            except Exception:  # noqa: BLE001 - closing a broken line
                pass
        self._client = None

    # ------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Open the serial line and read the gripper status (identity: a reply from device_id)."""
        if self._client is not None:
            return
        self._check_port()
        cli = ModbusSerialClient(self.cfg.port, framer=FramerType.RTU, baudrate=self.cfg.baudrate,
                                 bytesize=8, parity="N", stopbits=1, timeout=self.cfg.reply_timeout, retries=1)
        if not cli.connect():
            raise DeviceUnavailable(f"{self.name}: cannot open {self.cfg.port}")
        self._client = cli
        try:
            self.read_status()
        except Exception:
            self._close()
            raise

    def activate(self) -> None:
        """Activate (rACT 0 then 1) unless already active; wait for gSTA == 3."""
        self.configure()
        st = self.read_status()
        if st["gACT"] and st["gSTA"] == 3 and st["gFLT"] == 0:
            return
        self._write(0x00)
        self._write(0x01)
        deadline = time.monotonic() + self.cfg.activation_timeout
        while True:
            st = self.read_status()
            self._check_fault(st, activating=True)
            if st["gSTA"] == 3:
                return
            if time.monotonic() > deadline:
                raise DeviceFault(f"{self.name}: activation not complete after {self.cfg.activation_timeout:.1f} s "
                                  f"(gSTA {st['gSTA']})")
            time.sleep(self.cfg.poll_period)

    def deactivate(self) -> None:
        pass

    def cleanup(self) -> None:
        self._close()

    def shutdown(self) -> None:
        """Close the line; runs once, never raises (the gripper keeps its last command)."""
        if self._shut:
            return
        self._shut = True
        self._close()

    def status(self) -> dict:
        st = dict(self._last)
        out = {"name": self.name, "type": "robotiq_rtu", "port": self.cfg.port, "connected": self._client is not None}
        if st:
            out.update(activated=st["gSTA"] == 3, object=st["gOBJ"], fault=st["gFLT"], position=st["gPO"],
                       width_m=self.width_of(st["gPO"]))
        return out

    # ------------------------------------------------------------ gripping
    @staticmethod
    def width_of(pos: int) -> float:
        """Approximate finger opening (metres) for position count pos."""
        return max(0.0, STROKE_M * (1.0 - min(pos, CLOSED_POS) / CLOSED_POS))

    def force_to_count(self, force_n: float) -> int:
        """Grip force in newtons -> rFR (0..255)."""
        if not isinstance(force_n, (int, float)) or not FORCE_MIN_N <= force_n <= FORCE_MAX_N:
            raise MotionRefused(f"{self.name}: grip force must be within {FORCE_MIN_N:g}..{FORCE_MAX_N:g} N, "
                                f"got {force_n!r}")
        return int(round((force_n - FORCE_MIN_N) / (FORCE_MAX_N - FORCE_MIN_N) * 255))

    def move_to(self, position: int, *, speed: int | None = None, force: int | None = None) -> dict:
        """Go to position (0 open .. 255 closed) with speed / force counts (0..255); block until
        the fingers stop; return the final status."""
        for what, v in (("position", position), ("speed", speed), ("force", force)):
            if v is not None and (not isinstance(v, int) or not 0 <= v <= 255):
                raise MotionRefused(f"{self.name}: {what} must be an integer 0..255, got {v!r}")
        speed = self.cfg.speed if speed is None else speed
        force = self.cfg.force if force is None else force
        st = self.read_status()
        self._check_fault(st)
        if st["gSTA"] != 3:
            raise DeviceUnavailable(f"{self.name}: gripper not activated (activate() first)")
        self._write(0x09, position, speed, force)   # rACT | rGTO
        deadline = time.monotonic() + self.cfg.timeout
        time.sleep(self.cfg.poll_period)
        while True:
            st = self.read_status()
            self._check_fault(st)
            if st["gPR"] == position and st["gOBJ"] != OBJ_MOVING:
                return st
            if time.monotonic() > deadline:
                raise DeviceFault(f"{self.name}: fingers still moving {self.cfg.timeout:.1f} s after the command")
            time.sleep(self.cfg.poll_period)

    def open(self) -> None:
        """Open fully; raises DeviceFault if the fingers are blocked while opening."""
        st = self.move_to(0)
        if st["gOBJ"] == OBJ_CONTACT_OPENING:
            raise DeviceFault(f"{self.name}: fingers blocked while opening (position {st['gPO']})")

    def grip(self, *, force: float | None = None) -> GripResult:
        """Close with force in newtons (config force when None); holding when the fingers stopped
        on an object (gOBJ = 2)."""
        fr = self.cfg.force if force is None else self.force_to_count(force)
        st = self.move_to(255, force=fr)
        width = self.width_of(st["gPO"])
        if st["gOBJ"] == OBJ_CONTACT_CLOSING:
            return GripResult(True, f"object detected at {width * 1000:.1f} mm opening")
        return GripResult(False, "fingers closed without contact: nothing gripped")

    def holding(self) -> bool:
        """True while the fingers rest on an object after a close command."""
        st = self.read_status()
        self._check_fault(st)
        return st["gSTA"] == 3 and st["gGTO"] == 1 and st["gOBJ"] == OBJ_CONTACT_CLOSING
