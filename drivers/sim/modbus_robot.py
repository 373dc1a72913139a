"""Simulated PLC-fronted arm: a pymodbus TCP server that implements a register map's semantics
(handshake, heartbeat, flags, error codes) over the fake Han's arm kinematics and motion timing.

Follows the handshake described in cellctl.drivers.robot.modbus. Fault injection from outside:
``--control-port P`` opens a line-based TCP socket taking ``estop on|off``, ``safeguard on|off``,
``error [CODE]``, ``ack on|off`` (off: accept starts but never raise busy), ``delay S`` (reply
delay, a slow PLC), ``scan S`` (a written command is acted on S seconds later, as a PLC does on
its next scan); each line is answered ``OK`` or ``ERR <reason>``. Error codes it raises:
heartbeat lost (the map's ``heartbeat.lost_error_code``), 902 start while not ready,
903 target unreachable, 904 joint limit, 905 bad speed, 906 injected fault (default).
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
import threading
import time
from functools import partial

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cellctl.drivers.sim.simcli import port_arg, serve_until_signalled
from cellctl.config import ConfigError
from cellctl.drivers.robot.modbus import Flags, RegisterMap, dh_fk, load_register_map
from cellctl.drivers.sim.hans_controller import (DH_A, DH_ALPHA, DH_D, HOME_DEG, ROT_ACCEL_DEG, ROT_SPEED_DEG, ik,
                                                 reach_bound, trapezoid_fraction, trapezoid_time)

log = logging.getLogger(__name__)

ERR_NOT_READY = 902
ERR_UNREACHABLE = 903
ERR_JOINT_LIMIT = 904
ERR_BAD_SPEED = 905
ERR_INJECTED = 906


class ModbusRobotSim:
    """The PLC + arm model behind the register map (thread-safe; time advances on every access
    and on a 20 ms tick)."""

    def __init__(self, rmap: RegisterMap):
        self.map = rmap
        k = rmap.kinematics
        self._dh = ((np.asarray(k.dh_a), np.radians(k.dh_alpha_deg), np.asarray(k.dh_d)) if k is not None
                    else (DH_A, DH_ALPHA, DH_D))
        self._reach = reach_bound(self._dh[0], self._dh[2])
        self.lock = threading.RLock()
        self.holding: dict[int, int] = {}          # words written by the client
        self.q = HOME_DEG.copy()                  # deg
        self.motion: dict | None = None
        self.ready = self.busy = self.done = self.error = False
        self.estop = self.safeguard = False
        self.error_code = 0
        self.last_command = rmap.commands.idle
        self.hb_value: int | None = None
        self.hb_changed = 0.0
        self.starts = 0                           # motions started
        self.requested: list[np.ndarray] = []     # target poses T_base_tool (m) of every start request
        # test knobs
        self.never_ack = False                    # accept start but never raise busy
        self.response_delay = 0.0                 # s before every reply (a slow / hung PLC)
        self.echo_frozen = False                  # stop mirroring the heartbeat (PLC logic stalled)
        self.scan_time = 0.0                      # s a written command waits before the PLC acts on it
        self._pending: list[tuple[float, int]] = []   # (due time, command value) not yet acted on
        self.echo_value = 0

    # ------------------------------------------------------------ kinematics / motion
    def fk(self, q_deg) -> np.ndarray:
        return dh_fk(*self._dh, np.radians(q_deg))

    def _frac(self, m, now) -> float:
        return trapezoid_fraction(now - m["t0"], m["duration"], m["ratio"])

    def pose(self, now=None) -> np.ndarray:
        m = self.motion
        if m is not None and m["kind"] == "linear":
            s = min(self._frac(m, now or time.monotonic()), 1.0)
            T = np.eye(4)
            T[:3, :3] = Slerp([0, 1], Rotation.from_matrix(np.stack([m["T0"][:3, :3], m["T1"][:3, :3]])))([s]).as_matrix()[0]
            T[:3, 3] = m["T0"][:3, 3] + s * (m["T1"][:3, 3] - m["T0"][:3, 3])
            return T
        return self.fk(self.q)

    def _advance(self, now: float) -> None:
        m = self.motion
        if m is None:
            return
        s = self._frac(m, now)
        self.q = m["q0"] + min(s, 1.0) * (m["q1"] - m["q0"])
        if s >= 1.0:
            self.q = m["q1"].copy()
            self.motion = None
            self.busy, self.done = False, True

    def _halt(self) -> None:
        if self.motion is not None:
            m = self.motion
            if m["kind"] == "linear":
                T = self.pose()
                self._advance(time.monotonic())
                q = ik(T, np.radians(self.q), partial(dh_fk, *self._dh), self._reach)
                if q is not None:
                    self.q = np.degrees(q)
            else:
                self._advance(time.monotonic())
        self.motion = None
        self.busy = False

    def _fail(self, code: int) -> None:
        self._halt()
        self.error, self.error_code = True, code
        self.done = False

    def _value(self, name: str) -> float:
        r = self.map.registers[name]
        words = [self.holding.get(a, 0) for a in range(r.address, r.address + r.words)]
        return self.map.decode(name, words)

    def _raw(self, name: str) -> int:
        r = self.map.registers[name]
        return int(self.map.decode_raw(name, [self.holding.get(a, 0) for a in range(r.address, r.address + r.words)]))

    def _start(self) -> None:
        m = self.map
        if self.estop or self.safeguard:
            return
        if not self.ready or self.error:
            self._fail(ERR_NOT_READY)
            return
        if self.busy:
            return
        mtype = self._raw(m.move.type_register)
        q0, T0 = self.q.copy(), self.fk(self.q)
        if mtype == m.move.joint and m.joints.target is not None:
            q1 = np.degrees([self._value(n) for n in m.joints.target])
            v, a = math.degrees(self._value(m.move.speed_joint)), (
                math.degrees(self._value(m.move.accel_joint)) if m.move.accel_joint else 4 * math.degrees(
                    self._value(m.move.speed_joint)))
            kind, T1 = "joint", self.fk(q1)
            self.requested.append(T1)
        elif mtype == m.move.linear:
            T1 = m.values_to_pose([self._value(n) for n in m.pose.target])
            self.requested.append(T1)
            q = ik(T1, np.radians(q0), partial(dh_fk, *self._dh), self._reach)
            if q is None:
                self._fail(ERR_UNREACHABLE)
                return
            q1 = np.degrees(q)
            v = self._value(m.move.speed_linear) * 1000.0
            a = self._value(m.move.accel_linear) * 1000.0 if m.move.accel_linear else 4 * v
            kind = "linear"
        else:
            self._fail(ERR_BAD_SPEED)
            return
        if not (v > 0 and a > 0):
            self._fail(ERR_BAD_SPEED)
            return
        if m.joint_limits_deg is not None and any(not lo <= qi <= hi for qi, (lo, hi) in zip(q1, m.joint_limits_deg)):
            self._fail(ERR_JOINT_LIMIT)
            return
        if kind == "joint":
            dur = trapezoid_time(float(np.max(np.abs(q1 - q0))), v, a)
            ta = min(v / a, dur / 2)
        else:
            dlin = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])) * 1000.0
            dang = math.degrees(Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).magnitude())
            t_lin, t_rot = trapezoid_time(dlin, v, a), trapezoid_time(dang, ROT_SPEED_DEG, ROT_ACCEL_DEG)
            dur, ta = (t_lin, min(v / a, t_lin / 2)) if t_lin >= t_rot else (t_rot, min(ROT_SPEED_DEG / ROT_ACCEL_DEG, t_rot / 2))
        self.starts += 1
        if self.never_ack:
            return
        self.motion = {"kind": kind, "t0": time.monotonic(), "duration": dur,
                       "ratio": max(min(ta / dur, 0.5), 1e-6) if dur > 0 else 0.5,
                       "q0": q0, "q1": q1, "T0": T0, "T1": T1}
        self.busy, self.done = True, False
        self._advance(time.monotonic())

    def _on_command(self, value: int) -> None:
        c = self.map.commands
        if value == self.last_command:
            return
        self.last_command = value
        if value == c.start:
            self._start()
        elif value == c.stop:
            self._halt()
            self.done = False
        elif value == c.reset:
            if not self.estop:
                self.error, self.error_code = False, 0
        elif c.enable is not None and value == c.enable:
            if not (self.estop or self.safeguard or self.error):
                self.ready = True

    def _command_written(self, value: int) -> None:
        if self.scan_time > 0 or self._pending:
            self._pending.append((time.monotonic() + self.scan_time, value))
        else:
            self._on_command(value)

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self.lock:
            while self._pending and self._pending[0][0] <= now:
                self._on_command(self._pending.pop(0)[1])
            self._advance(now)
            hb = self.map.heartbeat
            if hb is not None and self.hb_value is not None and now - self.hb_changed > hb.timeout:
                self._fail(hb.lost_error_code)
                self.ready = False
                self.hb_value = None

    # ------------------------------------------------------------ fault injection
    def _safety_stop(self, kind: str, on: bool) -> None:
        with self.lock:
            setattr(self, kind, on)
            if on:
                self._halt()
                self.ready = self.done = False

    def set_estop(self, on: bool) -> None:
        self._safety_stop("estop", on)

    def set_safeguard(self, on: bool) -> None:
        self._safety_stop("safeguard", on)

    def inject_error(self, code: int = ERR_INJECTED) -> None:
        with self.lock:
            self._fail(code)
            self.ready = False

    # ------------------------------------------------------------ registers
    def status_words(self) -> dict[int, int]:
        m = self.map
        self.tick()
        out: dict[int, int] = {}
        flags = {"ready": self.ready and not self.error, "busy": self.busy, "done": self.done, "error": self.error,
                 "estop": self.estop, "safeguard": self.safeguard, "protective_stop": False, "reduced": False}
        words: dict[str, int] = {}
        for fname in Flags.model_fields:
            f = getattr(m.flags, fname)
            if f is not None and flags[fname]:
                words[f.reg] = words.get(f.reg, 0) | (1 << f.bit)
        for f in (getattr(m.flags, n) for n in Flags.model_fields):
            if f is not None:
                words.setdefault(f.reg, 0)

        def put(name, ws):
            out.update(zip(range(m.registers[name].address, m.registers[name].address + len(ws)), ws))

        for name, v in words.items():
            put(name, m.encode_raw(name, v))
        if m.handshake.error_code:
            put(m.handshake.error_code, m.encode_raw(m.handshake.error_code, self.error_code))
        if m.heartbeat is not None and m.heartbeat.echo:
            if not self.echo_frozen and self.hb_value is not None:
                self.echo_value = self.hb_value
            put(m.heartbeat.echo, m.encode_raw(m.heartbeat.echo, self.echo_value))
        for name, v in zip(m.pose.actual, m.pose_to_values(self.pose())):
            put(name, m.encode(name, v))
        for name, v in zip(m.joints.actual, np.radians(self.q)):
            put(name, m.encode(name, float(v)))
        return out

    async def action(self, fc, start_address, address, count, registers, set_values):
        """pymodbus SimDevice action: apply writes to the model, fill reads from it."""
        if self.response_delay:
            await asyncio.sleep(self.response_delay)
        with self.lock:
            if set_values is not None and fc in (6, 16):
                vals = set_values if isinstance(set_values, list) else [set_values]
                for i, v in enumerate(vals):
                    self.holding[address + i] = int(v)
                m = self.map
                creg = m.registers[m.commands.reg]
                if address <= creg.address < address + len(vals):
                    self._command_written(self._raw(m.commands.reg))
                hb = m.heartbeat
                if hb is not None:
                    hreg = m.registers[hb.reg]
                    if address <= hreg.address < address + len(vals):
                        v = self._raw(hb.reg)
                        if v != self.hb_value:
                            self.hb_value, self.hb_changed = v, time.monotonic()
                return None
            words = self.status_words() if (fc == 4 or self.map.status_table == "holding") else {}
            for a in range(address, address + count):
                if fc == 3 and a in self.holding and a not in words:
                    registers[a - start_address] = self.holding[a]
                elif a in words:
                    registers[a - start_address] = words[a]
        return None


class ModbusRobotServer:
    """pymodbus TCP server for a ModbusRobotSim, on its own asyncio loop in a thread."""

    def __init__(self, sim: ModbusRobotSim, host: str = "127.0.0.1", port: int = 0, device_id: int = 1):
        self.sim, self.host, self.req_port, self.device_id = sim, host, port, device_id
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="modbus-robot-sim")

    def _simdata(self):
        from pymodbus.simulator import DataType, SimData
        m = self.sim.map
        spans = sorted((r.address, r.address + r.words) for r in m.registers.values())
        merged: list[list[int]] = []
        for a, b in spans:
            if merged and a < merged[-1][1]:
                if m.status_table == "input":
                    raise ConfigError(["the simulator needs read and write registers at distinct addresses"])
            if merged and a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        return [SimData(a, count=b - a, values=0, datatype=DataType.REGISTERS) for a, b in merged]

    def _run(self):
        asyncio.run(self._main())

    async def _main(self):
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import SimDevice
        try:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            dev = SimDevice(id=self.device_id, simdata=self._simdata(), action=self.sim.action)
            server = ModbusTcpServer(dev, address=(self.host, self.req_port))
            await server.serve_forever(background=True)
            self.port = server.transport.sockets[0].getsockname()[1]
            self.server = server
        except BaseException as e:  # noqa: BLE001 - reported to the starting thread
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        while not self._stop.is_set():
            self.sim.tick()
            try:
                await asyncio.wait_for(self._stop.wait(), 0.02)
            except asyncio.TimeoutError:
                pass
        await server.shutdown()

    def start(self) -> "ModbusRobotServer":
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        return self

    def close(self):
        """Stop serving (idempotent); connected clients see the connection close."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        self._thread.join(5)


class ControlServer:
    """Line-based fault-injection socket for a ModbusRobotSim (sim only)."""

    def __init__(self, sim: ModbusRobotSim, host: str = "127.0.0.1", port: int = 0):
        import socketserver
        outer = sim

        class Handler(socketserver.StreamRequestHandler):
            def handle(self):
                for raw in self.rfile:
                    try:
                        reply = ControlServer.apply(outer, raw.decode("utf-8", "replace").split())
                    except (ValueError, IndexError) as e:
                        reply = f"ERR {e}"
                    self.wfile.write((reply + "\n").encode())

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True

        self.server = Server((host, port), Handler)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True).start()

    @staticmethod
    def apply(sim: ModbusRobotSim, words: list[str]) -> str:
        if not words:
            return "ERR empty command"
        cmd, args = words[0], words[1:]
        onoff = {"on": True, "off": False}
        if cmd == "estop":
            sim.set_estop(onoff[args[0]])
        elif cmd == "safeguard":
            sim.set_safeguard(onoff[args[0]])
        elif cmd == "error":
            sim.inject_error(int(args[0]) if args else ERR_INJECTED)
        elif cmd == "ack":
            sim.never_ack = not onoff[args[0]]
        elif cmd == "delay":
            sim.response_delay = max(0.0, float(args[0]))
        elif cmd == "scan":
            sim.scan_time = max(0.0, float(args[0]))
        else:
            return f"ERR unknown command {cmd!r}"
        return "OK"

    def close(self):
        self.server.shutdown()
        self.server.server_close()


_port = port_arg  # argparse type for ports


def main(argv: list[str] | None = None) -> int:
    """cellctl sim modbus-robot --map FILE [--host H] [--port P] [--device-id N]."""
    ap = argparse.ArgumentParser(prog="cellctl sim modbus-robot",
                                 description="simulated PLC-fronted arm serving a register map over Modbus TCP")
    ap.add_argument("--map", required=True, help="register map YAML")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=_port, default=502, help="TCP port; 0 picks a free one")
    ap.add_argument("--device-id", type=int, default=1)
    ap.add_argument("--control-port", type=_port, default=None, help="fault-injection socket (0 = free port)")
    args = ap.parse_args(argv)
    try:
        rmap = load_register_map(args.map)
        srv = ModbusRobotServer(ModbusRobotSim(rmap), args.host, args.port, args.device_id).start()
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"cannot start the Modbus server on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    ctl = None
    if args.control_port is not None:
        try:
            ctl = ControlServer(srv.sim, args.host, args.control_port)
        except OSError as e:
            print(f"cannot listen on {args.host}:{args.control_port}: {e.strerror}", file=sys.stderr)
            srv.close()
            return 2
    print(f"PORT {srv.port}", flush=True)
    if ctl is not None:
        print(f"CONTROL {ctl.port}", flush=True)

    def close():
        if ctl is not None:
            ctl.close()
        srv.close()
    return serve_until_signalled(close)


if __name__ == "__main__":
    sys.exit(main())
