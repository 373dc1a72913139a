"""Generic Modbus TCP robot driver, driven by a per-site YAML register map (an arm fronted by a PLC).

The map (validated at load, see RegisterMap) names every register with its address, data type
(int16 / uint16 / int32 / uint32 / float32), scale and unit, and gives them roles: the actual and
target tool pose and joints, move type, speeds, status flags, a command register and a heartbeat.

Handshake (the PLC side, implemented by cellctl sim modbus-robot, must follow it):
  1. cellctl writes the targets, move type and speeds, then ``command = start``.
  2. The PLC raises ``busy`` (and clears ``done``) within ``handshake.ack_timeout``; cellctl then
     writes ``command = idle`` (the PLC acts on changes of the command register).
  3. At the target the PLC clears ``busy`` and raises ``done``. A failed motion clears ``busy``
     and raises ``error`` with ``error_code``; ``command = stop`` halts (busy and done low).
  4. ``command = reset`` clears an error; ``command = enable`` (optional) powers the arm: ``ready``.
  Heartbeat: cellctl writes an incrementing counter every ``heartbeat.period`` s; the PLC mirrors
  it to ``heartbeat.echo`` and stops the arm (error ``heartbeat.lost_error_code``) when it has
  not changed for ``heartbeat.timeout`` s.
"""
from __future__ import annotations

import logging
import math
import struct
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cellctl.config import ConfigError, ModbusRobotConfig, WorkspaceConfig, _fmt_loc, _lines_of
from cellctl.drivers.base import SafetyState, ShutdownStopsMotion
from cellctl.drivers.robot._common import (check_joint_path, check_linear_path, check_positive, joint_target,
                                           near_pose, pose_target)
from cellctl.errors import DeviceError, DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.geometry import R_to_rotvec, make_T, rotvec_to_R
from cellctl.safety import check_target

log = logging.getLogger(__name__)

# unit -> (factor to SI, dimension)
UNITS = {
    "": (1.0, "none"), "count": (1.0, "none"),
    "m": (1.0, "length"), "mm": (1e-3, "length"),
    "rad": (1.0, "angle"), "deg": (math.pi / 180, "angle"),
    "m/s": (1.0, "speed_l"), "mm/s": (1e-3, "speed_l"),
    "rad/s": (1.0, "speed_j"), "deg/s": (math.pi / 180, "speed_j"),
    "m/s2": (1.0, "accel_l"), "mm/s2": (1e-3, "accel_l"),
    "rad/s2": (1.0, "accel_j"), "deg/s2": (math.pi / 180, "accel_j"),
    "s": (1.0, "time"), "ms": (1e-3, "time"),
}
WORDS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}
STRUCT = {"int16": "h", "uint16": "H", "int32": "i", "uint32": "I", "float32": "f"}


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class Register(_M):
    address: int = Field(..., ge=0, le=65535)
    type: Literal["int16", "uint16", "int32", "uint32", "float32"] = "uint16"
    scale: float = Field(1.0, description="value in `unit` = raw * scale")
    unit: str = ""
    access: Literal["read", "write"]

    @model_validator(mode="after")
    def _check(self):
        if self.unit not in UNITS:
            raise ValueError(f"unknown unit {self.unit!r}; known: {', '.join(u for u in UNITS if u)}")
        if not math.isfinite(self.scale) or self.scale == 0:
            raise ValueError("scale must be finite and non-zero")
        if self.address + WORDS[self.type] > 65536:
            raise ValueError("register runs past address 65535")
        return self

    @property
    def words(self) -> int:
        return WORDS[self.type]

    @property
    def dimension(self) -> str:
        return UNITS[self.unit][1]


class Flag(_M):
    reg: str = Field(..., alias="register")
    bit: int = Field(..., ge=0, le=15)


class Flags(_M):
    ready: Flag
    busy: Flag
    done: Flag
    error: Flag
    estop: Flag | None = None
    safeguard: Flag | None = None
    protective_stop: Flag | None = None
    reduced: Flag | None = None


Six = Annotated[list[str], Field(min_length=6, max_length=6)]


class PoseRoles(_M):
    rotation: Literal["euler_xyz", "rotvec"] = Field("euler_xyz",
                                                     description="euler_xyz: fixed-axis XYZ (R = Rz Ry Rx); rotvec: UR style")
    actual: Six
    target: Six


class JointRoles(_M):
    actual: Six
    target: Six | None = None


class MoveRoles(_M):
    type_register: str
    linear: int = 1
    joint: int = 2
    speed_linear: str
    accel_linear: str | None = None
    speed_joint: str | None = None
    accel_joint: str | None = None


class Commands(_M):
    reg: str = Field(..., alias="register")
    idle: int = 0
    start: int = 1
    stop: int = 2
    reset: int = 3
    enable: int | None = None

    @model_validator(mode="after")
    def _distinct(self):
        vals = [v for v in (self.idle, self.start, self.stop, self.reset, self.enable) if v is not None]
        if len(set(vals)) != len(vals):
            raise ValueError("command values idle/start/stop/reset/enable must be distinct")
        return self


class Handshake(_M):
    ack_timeout: float = Field(1.0, gt=0, le=60, description="s for busy or done to rise after start")
    done_timeout: float = Field(120.0, gt=0, description="s a motion may take")
    error_code: str | None = Field(None, description="status register holding the error code")


class Heartbeat(_M):
    reg: str = Field(..., alias="register")
    period: float = Field(0.2, gt=0, le=10)
    timeout: float = Field(1.0, gt=0, le=60, description="PLC stops the arm after this long without change")
    echo: str | None = None
    modulo: int = Field(65536, ge=2, le=65536)
    lost_error_code: int = Field(901, ge=0, le=65535)

    @model_validator(mode="after")
    def _period(self):
        if self.period * 2 > self.timeout:
            raise ValueError("heartbeat period must be at most half the timeout")
        return self


class Kinematics(_M):
    dh_a: list[float] = Field(..., min_length=6, max_length=6, description="m")
    dh_alpha_deg: list[float] = Field(..., min_length=6, max_length=6)
    dh_d: list[float] = Field(..., min_length=6, max_length=6, description="m")


class RegisterMap(_M):
    """A validated register map. Names used by any role must exist with the right access,
    unit dimension and data type; registers of one table must not overlap."""

    description: str = ""
    byte_order: Literal["big", "little"] = Field("big", description="byte order inside a 16-bit word")
    word_order: Literal["big", "little"] = Field("big", description="big: high word first in 32-bit values")
    status_table: Literal["holding", "input"] = "holding"
    registers: dict[str, Register]
    flags: Flags
    pose: PoseRoles
    joints: JointRoles
    move: MoveRoles
    commands: Commands
    handshake: Handshake = Field(default_factory=Handshake)
    heartbeat: Heartbeat | None = None
    kinematics: Kinematics | None = None
    joint_limits_deg: list[Annotated[list[float], Field(min_length=2, max_length=2)]] | None = Field(
        None, min_length=6, max_length=6)

    def role_problems(self) -> list[tuple[tuple, str]]:
        """(key path, message) for every role naming a missing register or one with the wrong
        access, unit dimension or data type, and for overlapping registers."""
        problems: list[tuple[tuple, str]] = []
        regs = self.registers

        def need(loc: tuple, name: str | None, access: str, dims: tuple[str, ...] | None = None,
                 integer: bool = False):
            if name is None:
                return
            if name not in regs:
                problems.append((loc, f"unknown register {name!r} (known: {', '.join(sorted(regs))})"))
                return
            r = regs[name]
            if r.access != access:
                problems.append((loc, f"register {name!r} must have access {access}, has {r.access}"))
            if dims is not None and r.dimension not in dims:
                problems.append((loc, f"register {name!r} has unit {r.unit!r}; expected a unit of "
                                      f"{' or '.join(dims)}"))
            if integer and r.type == "float32":
                problems.append((loc, f"register {name!r} must be an integer type, is float32"))

        for fname in Flags.model_fields:
            f = getattr(self.flags, fname)
            if f is not None:
                need(("flags", fname, "register"), f.reg, "read", ("none",), integer=True)
        for i, n in enumerate(self.pose.actual):
            need(("pose", "actual", i), n, "read", ("length",) if i < 3 else ("angle",))
        for i, n in enumerate(self.pose.target):
            need(("pose", "target", i), n, "write", ("length",) if i < 3 else ("angle",))
        for i, n in enumerate(self.joints.actual):
            need(("joints", "actual", i), n, "read", ("angle",))
        for i, n in enumerate(self.joints.target or []):
            need(("joints", "target", i), n, "write", ("angle",))
        m = self.move
        need(("move", "type_register"), m.type_register, "write", ("none",), integer=True)
        need(("move", "speed_linear"), m.speed_linear, "write", ("speed_l",))
        need(("move", "accel_linear"), m.accel_linear, "write", ("accel_l",))
        need(("move", "speed_joint"), m.speed_joint, "write", ("speed_j",))
        need(("move", "accel_joint"), m.accel_joint, "write", ("accel_j",))
        if self.joints.target is not None and m.speed_joint is None:
            problems.append((("move",), "speed_joint is required when joints.target is given"))
        need(("commands", "register"), self.commands.reg, "write", ("none",), integer=True)
        need(("handshake", "error_code"), self.handshake.error_code, "read", ("none",), integer=True)
        if self.heartbeat is not None:
            need(("heartbeat", "register"), self.heartbeat.reg, "write", ("none",), integer=True)
            need(("heartbeat", "echo"), self.heartbeat.echo, "read", ("none",), integer=True)
        # overlaps: one address space (holding), or two when the status is in the input table
        tables: dict[str, list[tuple[int, int, str]]] = {}
        for name, r in regs.items():
            table = "holding" if (r.access == "write" or self.status_table == "holding") else "input"
            tables.setdefault(table, []).append((r.address, r.address + r.words, name))
        for spans in tables.values():
            spans.sort()
            for (a0, a1, n0), (b0, b1, n1) in zip(spans, spans[1:]):
                if b0 < a1:
                    problems.append((("registers", n1, "address"),
                                     f"{n1!r} at {b0} overlaps {n0!r} (addresses {a0}..{a1 - 1})"))
        return problems

    # ------------------------------------------------------------ codec
    def encode(self, name: str, value_si: float) -> list[int]:
        """SI value -> register words for register ``name`` (raises ValueError when it does not fit)."""
        r = self.registers[name]
        factor = UNITS[r.unit][0]
        raw = value_si / factor / r.scale
        if not math.isfinite(raw):
            raise ValueError(f"register {name}: value {value_si!r} is not finite")
        if r.type != "float32":
            raw = int(round(raw))
            bits = 16 * r.words
            lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if r.type.startswith("int") else (0, (1 << bits) - 1)
            if not lo <= raw <= hi:
                raise ValueError(f"register {name}: value {value_si:g} (raw {raw}) outside {r.type} range")
        elif abs(raw) > 3.4e38:
            raise ValueError(f"register {name}: value {value_si:g} outside float32 range")
        data = struct.pack(">" + STRUCT[r.type], raw)
        return self._bytes_to_words(data)

    def decode(self, name: str, words: list[int]) -> float:
        """Register words -> SI value for register ``name``."""
        r = self.registers[name]
        data = self._words_to_bytes(words[:r.words])
        raw = struct.unpack(">" + STRUCT[r.type], data)[0]
        return raw * r.scale * UNITS[r.unit][0]

    def encode_raw(self, name: str, raw: int) -> list[int]:
        """Integer raw value (no scale / unit) -> words."""
        r = self.registers[name]
        return self._bytes_to_words(struct.pack(">" + STRUCT[r.type], raw))

    def decode_raw(self, name: str, words: list[int]) -> int | float:
        r = self.registers[name]
        return struct.unpack(">" + STRUCT[r.type], self._words_to_bytes(words[:r.words]))[0]

    def _bytes_to_words(self, data: bytes) -> list[int]:
        words = [data[i:i + 2] for i in range(0, len(data), 2)]
        if self.byte_order == "little":
            words = [w[::-1] for w in words]
        if self.word_order == "little":
            words = words[::-1]
        return [int.from_bytes(w, "big") for w in words]

    def _words_to_bytes(self, words: list[int]) -> bytes:
        ws = [int(w).to_bytes(2, "big") for w in words]
        if self.word_order == "little":
            ws = ws[::-1]
        if self.byte_order == "little":
            ws = [w[::-1] for w in ws]
        return b"".join(ws)

    def read_runs(self) -> list[tuple[int, int]]:
        """(address, count) runs of adjacent read registers, each at most 125 words: the status
        is read with one request per run, never across undefined addresses."""
        spans = sorted((r.address, r.address + r.words) for r in self.registers.values() if r.access == "read")
        runs: list[list[int]] = []
        for a, b in spans:
            if runs and a <= runs[-1][1] and b - runs[-1][0] <= 125:
                runs[-1][1] = max(runs[-1][1], b)
            else:
                runs.append([a, b])
        return [(a, b - a) for a, b in runs]

    def pose_to_values(self, T: np.ndarray) -> list[float]:
        """T_base_tool -> the 6 pose values (m, rad) in the map's rotation convention."""
        from scipy.spatial.transform import Rotation
        T = np.asarray(T, dtype=float)
        rot = (Rotation.from_matrix(T[:3, :3]).as_euler("xyz") if self.pose.rotation == "euler_xyz"
               else R_to_rotvec(T[:3, :3]))
        return [*map(float, T[:3, 3]), *map(float, rot)]

    def values_to_pose(self, v) -> np.ndarray:
        from scipy.spatial.transform import Rotation
        R = (Rotation.from_euler("xyz", v[3:6]).as_matrix() if self.pose.rotation == "euler_xyz"
             else rotvec_to_R(v[3:6]))
        return make_T(R, v[:3])


def parse_register_map(text: str, source: str = "<map>") -> RegisterMap:
    """Validate register-map YAML text; ConfigError lines name the file, line and key."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise ConfigError([f"{source}{f':{mark.line + 1}' if mark else ''}: not valid YAML"]) from None
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: a register map must be a mapping"])
    lines = _lines_of(text)

    def where(loc: tuple) -> str:
        line = next((lines[loc[:k]] for k in range(len(loc), 0, -1) if loc[:k] in lines), None)
        return f"{source}{f':{line}' if line else ''}: {_fmt_loc(loc)}"

    try:
        rmap = RegisterMap.model_validate(data)
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
            msg = {"extra_forbidden": "unknown key", "missing": "required key is missing"}.get(err["type"], err["msg"])
            msgs.append(f"{where(loc)}: {msg}")
        raise ConfigError(msgs) from None
    problems = rmap.role_problems()
    if problems:
        raise ConfigError([f"{where(loc)}: {msg}" for loc, msg in problems])
    return rmap


def load_register_map(path: str | Path) -> RegisterMap:
    """Load and validate a register-map YAML file (ConfigError on any problem)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError([f"{p}: cannot read register map: {e.strerror}"]) from None
    return parse_register_map(text, str(p))


class HandshakeTimeout(DeviceFault):
    """The PLC did not acknowledge or finish a motion within the map's handshake timeouts."""


class ModbusMotionFailed(DeviceFault):
    """A motion ended without ``done``: error flag (``code``), stop, or a safety stop."""

    def __init__(self, msg: str, code: int = 0):
        self.code = code
        super().__init__(msg)


class ModbusRobot(ShutdownStopsMotion):
    """Robot protocol over Modbus TCP through a register map.

    Units: T_base_tool metres, joints radians, speed m/s or rad/s, accel m/s^2 or rad/s^2.
    Targets are checked against the workspace (and the speed caps) before anything is written;
    joint moves need ``kinematics`` in the map for that check and are refused without it.
    """

    def __init__(self, name: str, cfg: ModbusRobotConfig, workspace: WorkspaceConfig | None = None, *,
                 base_dir: str | Path | None = None):
        self.name = name
        self.cfg = cfg
        self.workspace = workspace if workspace is not None else WorkspaceConfig()
        p = Path(cfg.register_map).expanduser()
        self.map_path = p if p.is_absolute() or base_dir is None else Path(base_dir) / p
        self.map: RegisterMap | None = None
        self._client = None
        self._stop_client = None
        self._lock = threading.RLock()
        self._stop_lock = threading.Lock()
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self._hb_value = 0
        self._hb_sent_at = 0.0
        self._echo_seen = (None, 0.0)
        self._stop_event = threading.Event()
        self._last: dict = {}
        self._shut = False

    # ------------------------------------------------------------ wire
    def _connect_client(self):
        from pymodbus.client import ModbusTcpClient
        c = ModbusTcpClient(self.cfg.host, port=self.cfg.port, timeout=self.cfg.timeout, retries=0)
        if not c.connect():
            raise DeviceUnavailable(f"{self.name}: cannot connect to Modbus server {self.cfg.host}:{self.cfg.port}")
        return c

    def _io(self, what: str, fn, *args, client=None, **kw):
        from pymodbus.exceptions import ModbusException
        lock = self._lock if client is None else self._stop_lock
        failure = None
        with lock:
            c = client or self._client
            if c is None:
                raise DeviceUnavailable(f"{self.name}: not connected (configure() first)")
            try:
                rr = fn(c, *args, device_id=self.cfg.device_id, **kw)
            except ModbusException as e:
                failure = f"{what}: {e}"
            except OSError as e:
                failure = f"{what}: connection error: {e}"
        if failure is not None:
            if client is None:
                self._drop()          # outside the lock: it waits for the heartbeat thread
            raise DeviceUnavailable(f"{self.name}: {failure}")
        if rr.isError():
            raise DeviceFault(f"{self.name}: {what}: Modbus exception code {getattr(rr, 'exception_code', '?')}")
        return rr

    def _write_values(self, items: list[tuple[str, list[int]]], *, client=None) -> None:
        """Write (register name, words) pairs, one FC16 per run of adjacent registers."""
        from pymodbus.client import ModbusTcpClient
        m = self.map
        items = sorted(items, key=lambda it: m.registers[it[0]].address)
        run_addr, run_words, last_end = None, [], None
        runs = []
        for name, words in items:
            a = m.registers[name].address
            if run_addr is not None and a == last_end:
                run_words += words
            else:
                if run_addr is not None:
                    runs.append((run_addr, run_words))
                run_addr, run_words = a, list(words)
            last_end = a + len(words)
        if run_addr is not None:
            runs.append((run_addr, run_words))
        for addr, words in runs:
            for i in range(0, len(words), 120):
                self._io(f"write registers at {addr + i}", ModbusTcpClient.write_registers, addr + i,
                         words[i:i + 120], client=client)

    def _command(self, value: int, *, client=None) -> None:
        self._write_values([(self.map.commands.reg, self.map.encode_raw(self.map.commands.reg, value))],
                           client=client)

    def _drop(self):
        self._hb_stop.set()
        # wait for a request in flight (the heartbeat's, say) before closing under it
        got = self._lock.acquire(timeout=self.cfg.timeout + 0.5)
        try:
            for c in (self._client, self._stop_client):
                if c is not None:
                    try:
                        c.close()
                    except Exception:  # noqa: BLE001 - closing a broken connection
                        pass
            self._client = self._stop_client = None
        finally:
            if got:
                self._lock.release()
        t = self._hb_thread
        if t is not None and t is not threading.current_thread():
            t.join(self.cfg.timeout + 0.5)

    # ------------------------------------------------------------ status
    def read_status(self) -> dict:
        """Read every status register in one span: flags, pose (T_base_tool), joints (rad),
        error code and heartbeat echo."""
        from pymodbus.client import ModbusTcpClient
        m = self.map
        if m is None:
            raise DeviceUnavailable(f"{self.name}: not configured")
        fn = ModbusTcpClient.read_holding_registers if m.status_table == "holding" else ModbusTcpClient.read_input_registers
        mem: dict[int, int] = {}
        for addr, count in m.read_runs():
            rr = self._io(f"read status at {addr}", fn, addr, count=count)
            regs = list(rr.registers)
            if len(regs) != count:
                raise DeviceFault(f"{self.name}: read at {addr} returned {len(regs)} registers, expected {count}")
            mem.update(zip(range(addr, addr + count), regs))

        def reg(name):
            r = m.registers[name]
            return [mem[a] for a in range(r.address, r.address + r.words)]

        st: dict = {}
        for fname in Flags.model_fields:
            f = getattr(m.flags, fname)
            st[fname] = bool((int(m.decode_raw(f.reg, reg(f.reg))) >> f.bit) & 1) if f else False
        st["T_base_tool"] = m.values_to_pose([m.decode(n_, reg(n_)) for n_ in m.pose.actual])
        st["joints"] = np.array([m.decode(n_, reg(n_)) for n_ in m.joints.actual])
        st["error_code"] = int(m.decode_raw(m.handshake.error_code, reg(m.handshake.error_code))) \
            if m.handshake.error_code else 0
        if m.heartbeat is not None and m.heartbeat.echo:
            echo = int(m.decode_raw(m.heartbeat.echo, reg(m.heartbeat.echo)))
            st["heartbeat_echo"] = echo
            now = time.monotonic()
            if echo != self._echo_seen[0]:
                self._echo_seen = (echo, now)
            elif (self._hb_thread is not None and self._hb_thread.is_alive()
                  and now - self._echo_seen[1] > m.heartbeat.timeout):
                raise DeviceUnavailable(f"{self.name}: PLC heartbeat echo unchanged for "
                                        f"{now - self._echo_seen[1]:.1f} s")
        self._last = st
        return st

    # ------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Load and validate the register map (ConfigError), connect, read the status once."""
        if self._client is not None:
            return
        if self.map is None:
            self.map = load_register_map(self.map_path)
        self._client = self._connect_client()
        try:
            self._stop_client = self._connect_client()
            self.read_status()
        except DeviceError:
            self._drop()
            raise
        self._start_heartbeat()

    def _start_heartbeat(self):
        hb = self.map.heartbeat
        if hb is None:
            return
        self._hb_stop = threading.Event()
        stop_evt = self._hb_stop

        def beat():
            while not stop_evt.is_set():
                self._hb_value = (self._hb_value + 1) % hb.modulo
                try:
                    self._write_values([(hb.reg, self.map.encode_raw(hb.reg, self._hb_value))])
                    self._hb_sent_at = time.monotonic()
                except DeviceError as e:
                    if not stop_evt.is_set():
                        log.warning("%s: heartbeat write failed: %s", self.name, e)
                    return
                stop_evt.wait(hb.period)

        self._hb_thread = threading.Thread(target=beat, daemon=True, name=f"{self.name}-heartbeat")
        self._hb_thread.start()

    def activate(self) -> None:
        """Enable the arm (command ``enable`` when the map has one) and wait for ``ready``.
        E-stops and safeguard stops are never cleared from here."""
        self.configure()
        st = self.read_status()
        self._refuse_on_safety(st)
        if st["error"]:
            raise ModbusMotionFailed(f"{self.name}: PLC reports error {st['error_code']}; reset() first",
                                     st["error_code"])
        if st["ready"]:
            return
        if self.map.commands.enable is None:
            raise DeviceUnavailable(f"{self.name}: arm not ready and the map has no enable command")
        self._command(self.map.commands.enable)
        deadline = time.monotonic() + self.map.handshake.ack_timeout
        while not self.read_status()["ready"]:
            if time.monotonic() > deadline:
                raise HandshakeTimeout(f"{self.name}: ready not raised {self.map.handshake.ack_timeout:.1f} s after enable")
            time.sleep(self.cfg.poll_period)
        self._command(self.map.commands.idle)

    def deactivate(self) -> None:
        if self._client is not None:
            self.stop()

    def cleanup(self) -> None:
        self._drop()

    def _connected(self) -> bool:
        return self._client is not None

    def status(self) -> dict:
        st = self._last
        return {"name": self.name, "type": "modbus", "host": self.cfg.host, "port": self.cfg.port,
                "connected": self._client is not None,
                **{k: bool(st.get(k, False)) for k in ("ready", "busy", "done", "error", "estop", "safeguard")},
                "error_code": int(st.get("error_code", 0))}

    # ------------------------------------------------------------ Robot protocol
    def tcp_pose(self) -> np.ndarray:
        """T_base_tool, 4x4, metres."""
        return self.read_status()["T_base_tool"]

    def joints(self) -> np.ndarray:
        """Joint positions, radians."""
        return self.read_status()["joints"]

    def safety(self) -> SafetyState:
        st = self.read_status()
        if st["estop"]:
            return SafetyState.ESTOP
        if st["safeguard"]:
            return SafetyState.SAFEGUARD_STOP
        if st["protective_stop"]:
            return SafetyState.PROTECTIVE_STOP
        if st["error"]:
            return SafetyState.FAULT
        if st["reduced"]:
            return SafetyState.REDUCED
        return SafetyState.NORMAL

    def is_moving(self) -> bool:
        return self.read_status()["busy"]

    def forward_kinematics(self, q) -> np.ndarray:
        """T_base_tool (m) for joints q (rad) from the map's DH parameters."""
        k = self.map.kinematics
        if k is None:
            raise MotionRefused(f"{self.name}: the register map has no kinematics; joint targets cannot be "
                                "checked against the workspace")
        return dh_fk(np.asarray(k.dh_a, float), np.radians(k.dh_alpha_deg), np.asarray(k.dh_d, float), q)

    def _refuse_on_safety(self, st: dict):
        if st["estop"]:
            raise DeviceFault(f"{self.name}: emergency stop active, motion refused")
        if st["safeguard"]:
            raise DeviceFault(f"{self.name}: safeguard stop active, motion refused")
        if st["protective_stop"]:
            raise DeviceFault(f"{self.name}: protective stop active, motion refused")

    def _encode_all(self, pairs: list[tuple[str | None, float]]) -> list[tuple[str, list[int]]]:
        out = []
        for reg, v in pairs:
            if reg is None:
                continue
            try:
                out.append((reg, self.map.encode(reg, v)))
            except ValueError as e:
                raise MotionRefused(f"{self.name}: {e}") from None
        return out

    def move_l(self, T_base_tool, *, speed: float = 0.25, accel: float = 1.2, wait: bool = True) -> None:
        """Linear move to T_base_tool (4x4, metres); speed m/s, accel m/s^2. The target, and the way
        there (when the arm starts inside), must lie in the workspace."""
        T_base_tool = pose_target(self.name, T_base_tool, self.workspace)
        if self.map is None:
            raise DeviceUnavailable(f"{self.name}: not configured")
        lim = self.cfg.limits
        check_positive(self.name, "speed", speed, lim.max_speed_l, "m/s")
        check_positive(self.name, "accel", accel, lim.max_accel_l, "m/s^2")
        m = self.map
        vals = m.pose_to_values(T_base_tool)
        items = self._encode_all(list(zip(m.pose.target, vals)) +
                                 [(m.move.speed_linear, speed), (m.move.accel_linear, accel)])
        items.append((m.move.type_register, m.encode_raw(m.move.type_register, m.move.linear)))
        check_linear_path(self.name, self.tcp_pose(), T_base_tool, self.workspace)
        self._run(items, wait, lambda st: near_pose(st["T_base_tool"], T_base_tool))

    def move_j(self, q, *, speed: float = 1.0, accel: float = 1.4, wait: bool = True) -> None:
        """Joint move to q (6 joints, radians); speed rad/s, accel rad/s^2. The tool pose at q, and
        the poses along the joint-interpolated way there (when the arm starts inside), must lie in
        the workspace."""
        m = self.map
        if m is None:
            raise DeviceUnavailable(f"{self.name}: not configured")
        if m.joints.target is None:
            raise MotionRefused(f"{self.name}: the register map has no joint target registers")
        q = joint_target(self.name, q)
        lim = self.cfg.limits
        check_positive(self.name, "speed", speed, lim.max_speed_j, "rad/s")
        check_positive(self.name, "accel", accel, lim.max_accel_j, "rad/s^2")
        if m.joint_limits_deg is not None:
            for i, (qi, (lo, hi)) in enumerate(zip(np.degrees(q), m.joint_limits_deg)):
                if not lo <= qi <= hi:
                    raise MotionRefused(f"{self.name}: joint {i + 1} target {qi:.1f} deg outside [{lo:g}, {hi:g}] deg")
        check_target(self.forward_kinematics(q), self.workspace)
        items = self._encode_all(list(zip(m.joints.target, q)) +
                                 [(m.move.speed_joint, speed), (m.move.accel_joint, accel)])
        items.append((m.move.type_register, m.encode_raw(m.move.type_register, m.move.joint)))
        check_joint_path(self.name, self.forward_kinematics, self.joints(), q, self.workspace)
        self._run(items, wait, lambda st: bool(np.max(np.abs(st["joints"] - q)) < math.radians(0.05)))

    def _run(self, items, wait: bool, at_target):
        """Write the motion ``items``, start it and wait for the PLC's acknowledgement (then for the
        end when ``wait``); ``at_target(status)`` tells whether the arm already is where it goes."""
        m = self.map
        st = self.read_status()
        self._refuse_on_safety(st)
        if st["error"]:
            raise ModbusMotionFailed(f"{self.name}: PLC reports error {st['error_code']}, motion refused; reset() first",
                                     st["error_code"])
        if not st["ready"]:
            raise DeviceUnavailable(f"{self.name}: arm not ready; activate() first")
        if st["busy"]:
            raise DeviceUnavailable(f"{self.name}: arm is busy with another motion")
        self._stop_event.clear()
        stale_done = st["done"]
        self._write_values(items)
        self._command(m.commands.start)
        # acknowledge: busy (or done for a zero-length move) within ack_timeout. A done still high
        # from the last motion acknowledges nothing (a PLC acts on the start at its next scan)
        # unless the arm already is at the target.
        t0 = time.monotonic()
        while True:
            st = self.read_status()
            if st["busy"] or (st["done"] and (not stale_done or at_target(st))):
                break
            if not st["done"]:
                stale_done = False
            if st["error"]:
                self._command(m.commands.idle)
                raise ModbusMotionFailed(f"{self.name}: PLC refused the motion with error {st['error_code']}",
                                         st["error_code"])
            if time.monotonic() - t0 > m.handshake.ack_timeout:
                self._command(m.commands.idle)
                raise HandshakeTimeout(f"{self.name}: PLC did not acknowledge the motion (busy) within "
                                       f"{m.handshake.ack_timeout:.1f} s")
            time.sleep(self.cfg.poll_period)
        self._command(m.commands.idle)
        if wait:
            self.wait_motion()

    def wait_motion(self) -> None:
        """Block until the current motion is done; raise ModbusMotionFailed / HandshakeTimeout."""
        m = self.map
        deadline = time.monotonic() + m.handshake.done_timeout
        while True:
            st = self.read_status()
            self._refuse_on_safety(st)
            if st["error"]:
                raise ModbusMotionFailed(f"{self.name}: motion failed with error {st['error_code']}",
                                         st["error_code"])
            if not st["busy"]:
                if st["done"]:
                    return
                raise ModbusMotionFailed(f"{self.name}: motion stopped before reaching its target")
            if time.monotonic() > deadline:
                self.stop()
                raise HandshakeTimeout(f"{self.name}: motion not done within {m.handshake.done_timeout:.0f} s; stopped")
            time.sleep(self.cfg.poll_period)

    def stop(self) -> None:
        """Write ``command = stop`` on the separate stop connection; never blocks longer than the
        Modbus timeout; safe from any thread."""
        self._stop_event.set()
        c = self._stop_client
        if c is None or self.map is None:
            return
        try:
            self._command(self.map.commands.stop, client=c)
        except DeviceError as e:
            log.warning("%s: stop command failed: %s", self.name, e)

    def reset(self) -> None:
        """Clear a PLC error (``command = reset``), then re-enable."""
        self._command(self.map.commands.reset)
        deadline = time.monotonic() + self.map.handshake.ack_timeout
        while self.read_status()["error"]:
            if time.monotonic() > deadline:
                raise HandshakeTimeout(f"{self.name}: error not cleared {self.map.handshake.ack_timeout:.1f} s after reset")
            time.sleep(self.cfg.poll_period)
        self._command(self.map.commands.idle)
        self.activate()


def dh_fk(a, alpha, d, q) -> np.ndarray:
    """Standard-DH forward kinematics: a, d in metres, alpha and q in radians -> T_base_tool."""
    T = np.eye(4)
    for ai, al, di, th in zip(a, alpha, d, np.asarray(q, dtype=float)):
        ct, st_, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st_ * ca, st_ * sa, ai * ct], [st_, ct * ca, -ct * sa, ai * st_],
                          [0, sa, ca, di], [0, 0, 0, 1.0]])
    return T
