"""Fake Robotiq 2F-85: a Modbus RTU slave (id 9) over a pseudo-terminal or a TCP socket carrying
the RTU byte stream, with the gripper's register protocol, activation, finger timing, object
detection and fault codes.

Registers (Robotiq 2F-85 manual): robot output (write FC16, read FC03) at 0x03E8, 3 words
[ACTION<<8, rPR, rSP<<8 | rFR]; gripper input (read FC03/FC04) at 0x07D0, 3 words
[STATUS<<8, gFLT<<8 | gPR, gPO<<8 | gCU]. Finger model: position 0 (85 mm open) .. 230 (closed),
speed 20..150 mm/s for rSP 0..255; with ``object_width_mm`` set, closing fingers stop on the
object and report gOBJ = 2.

Sim-only control registers (not on a real gripper), written with FC06/FC16 by a test or an
operator tool: 0x0F00 fault code to raise (0 clears), 0x0F01 object width in 0.1 mm (0xFFFF: none).
"""
from __future__ import annotations

import argparse
import os
import select
import socket
import struct
import sys
import threading
import time
import tty
from cellctl.drivers.sim.simcli import port_arg, serve_until_signalled

OUTPUT_ADDR = 0x03E8
INPUT_ADDR = 0x07D0
SIM_FAULT_ADDR = 0x0F00
SIM_OBJECT_ADDR = 0x0F01
STROKE_MM = 85.0
CLOSED_POS = 230          # position count where the fingers touch
MIN_SPEED_MM_S, MAX_SPEED_MM_S = 20.0, 150.0

# gFLT fault codes (Robotiq 2F-85 manual)
FLT_NONE = 0x00
FLT_ACTION_DELAYED = 0x05
FLT_NOT_ACTIVATED = 0x07
FLT_OVER_TEMPERATURE = 0x08
FLT_NO_COMMUNICATION = 0x09
FLT_UNDER_VOLTAGE = 0x0A
FLT_AUTO_RELEASE = 0x0B
FLT_INTERNAL = 0x0C
FLT_ACTIVATION = 0x0D
FLT_OVERCURRENT = 0x0E
FLT_AUTO_RELEASE_DONE = 0x0F


def crc16(data: bytes) -> int:
    """Modbus RTU CRC-16 (polynomial 0xA001, init 0xFFFF)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(body: bytes) -> bytes:
    return body + struct.pack("<H", crc16(body))


def pos_to_width_mm(pos: float) -> float:
    return max(0.0, STROKE_MM * (1.0 - min(pos, CLOSED_POS) / CLOSED_POS))


def width_mm_to_pos(w: float) -> float:
    return CLOSED_POS * (1.0 - max(0.0, min(w, STROKE_MM)) / STROKE_MM)


class RobotiqSim:
    """Register model and finger motion of one 2F-85 (thread-safe)."""

    def __init__(self, device_id: int = 9, object_width_mm: float | None = None, activation_time: float = 0.5):
        self.device_id = device_id
        self.object_width_mm = object_width_mm
        self.activation_time = activation_time
        self.lock = threading.RLock()
        self.out = [0, 0, 0]              # robot output words as written
        self.pos = 0.0                    # finger position count (float)
        self.gsta = 0
        self.gobj = 0
        self.gflt = FLT_NONE
        self.forced_fault: int | None = None
        self.activation_t0: float | None = None
        self.target: float | None = None
        self.speed_cps = 0.0              # counts per second
        self.t_last = time.monotonic()
        self.writes = 0
        self.silent = False               # stop answering (a cut cable)

    # ------------------------------------------------------------ model
    @property
    def ract(self) -> int:
        return (self.out[0] >> 8) & 0x01

    @property
    def rgto(self) -> int:
        return (self.out[0] >> 11) & 0x01

    @property
    def ratr(self) -> int:
        return (self.out[0] >> 12) & 0x01

    def _update(self) -> None:
        now = time.monotonic()
        dt, self.t_last = now - self.t_last, now
        if self.activation_t0 is not None:
            # activation: the fingers open fully, then gSTA = 3
            self.pos = max(0.0, self.pos - dt * self._cps(255))
            if now - self.activation_t0 >= self.activation_time and self.pos <= 0.0:
                self.activation_t0 = None
                self.gsta = 3
            return
        if self.target is None or self.gsta != 3:
            return
        step = self.speed_cps * dt
        stop_at = None
        if self.object_width_mm is not None and self.target > self.pos:
            contact = width_mm_to_pos(self.object_width_mm)
            if self.pos <= contact <= self.target:
                stop_at = contact
        goal = self.target if stop_at is None else stop_at
        if abs(goal - self.pos) <= step:
            self.pos = goal
            if stop_at is not None and stop_at < self.target:
                self.gobj = 2
            else:
                self.gobj = 3
            self.target = None
        else:
            self.pos += step if goal > self.pos else -step

    @staticmethod
    def _cps(rsp: int) -> float:
        mm_s = MIN_SPEED_MM_S + (MAX_SPEED_MM_S - MIN_SPEED_MM_S) * rsp / 255.0
        return mm_s * CLOSED_POS / STROKE_MM

    def _on_write(self) -> None:
        self.writes += 1
        if self.forced_fault is not None:
            return
        if not self.ract:
            self.gsta, self.gobj, self.gflt = 0, 0, FLT_NONE
            self.activation_t0, self.target = None, None
            if self.rgto:
                self.gflt = FLT_NOT_ACTIVATED
            return
        if self.gsta == 0:
            self.gsta = 1
            self.activation_t0 = time.monotonic()
            self.gflt = FLT_NONE
        if self.rgto:
            if self.gsta != 3:
                self.gflt = FLT_ACTION_DELAYED
                return
            self.gflt = FLT_NONE
            rpr = self.out[1] & 0xFF
            self.target = float(min(rpr, 255))
            if self.target > CLOSED_POS:
                self.target = float(CLOSED_POS) if self.object_width_mm is None else self.target
            self.speed_cps = self._cps((self.out[2] >> 8) & 0xFF)
            self.gobj = 0
            if abs(self.target - self.pos) < 1e-9:
                self.gobj, self.target = 3, None

    def inject_fault(self, code: int | None) -> None:
        """Raise gFLT = code (None clears it); a major fault stops the fingers."""
        with self.lock:
            self._update()
            self.forced_fault = code
            self.gflt = FLT_NONE if code is None else code
            if code is not None and code >= FLT_OVER_TEMPERATURE:
                self.target = None

    def input_words(self) -> list[int]:
        self._update()
        status = (self.ract << 0) | (self.rgto << 3) | (self.gsta << 4) | (self.gobj << 6)
        gpo = int(round(self.pos))
        gcu = (self.out[2] & 0xFF) // 8 if self.gobj == 2 else (10 if self.target is not None else 0)
        return [status << 8, (self.gflt << 8) | (self.out[1] & 0xFF), (gpo << 8) | gcu]

    def width_mm(self) -> float:
        with self.lock:
            self._update()
            return pos_to_width_mm(self.pos)

    # ------------------------------------------------------------ Modbus PDU
    def handle_frame(self, frame: bytes) -> bytes | None:
        """One RTU request (CRC checked by the caller) -> RTU reply, or None (other slave)."""
        unit, fc = frame[0], frame[1]
        if unit != self.device_id or self.silent:
            return None
        with self.lock:
            if fc in (3, 4):
                addr, count = struct.unpack(">HH", frame[2:6])
                words = self._read(addr, count, fc)
                if words is None:
                    return with_crc(bytes([unit, fc | 0x80, 2]))
                return with_crc(bytes([unit, fc, 2 * count]) + struct.pack(f">{count}H", *words))
            if fc == 16:
                addr, count, nbytes = struct.unpack(">HHB", frame[2:7])
                words = list(struct.unpack(f">{count}H", frame[7:7 + nbytes]))
                if addr in (SIM_FAULT_ADDR, SIM_OBJECT_ADDR) and count == 1:
                    self._sim_control(addr, words[0])
                    return with_crc(bytes([unit, fc]) + struct.pack(">HH", addr, count))
                if not (OUTPUT_ADDR <= addr and addr + count <= OUTPUT_ADDR + 3):
                    return with_crc(bytes([unit, fc | 0x80, 2]))
                self._update()
                for i, w in enumerate(words):
                    self.out[addr - OUTPUT_ADDR + i] = w
                self._on_write()
                return with_crc(bytes([unit, fc]) + struct.pack(">HH", addr, count))
            if fc == 6:
                addr, value = struct.unpack(">HH", frame[2:6])
                if addr in (SIM_FAULT_ADDR, SIM_OBJECT_ADDR):
                    self._sim_control(addr, value)
                    return with_crc(frame[:6])
                if not OUTPUT_ADDR <= addr < OUTPUT_ADDR + 3:
                    return with_crc(bytes([unit, fc | 0x80, 2]))
                self._update()
                self.out[addr - OUTPUT_ADDR] = value
                self._on_write()
                return with_crc(frame[:6])
            return with_crc(bytes([unit, fc | 0x80, 1]))

    def _sim_control(self, addr: int, value: int) -> None:
        if addr == SIM_FAULT_ADDR:
            self.inject_fault(value or None)
        else:
            self.object_width_mm = None if value == 0xFFFF else value / 10.0

    def _read(self, addr: int, count: int, fc: int) -> list[int] | None:
        if INPUT_ADDR <= addr and addr + count <= INPUT_ADDR + 3:
            w = self.input_words()
            return w[addr - INPUT_ADDR: addr - INPUT_ADDR + count]
        if fc == 3 and OUTPUT_ADDR <= addr and addr + count <= OUTPUT_ADDR + 3:
            return self.out[addr - OUTPUT_ADDR: addr - OUTPUT_ADDR + count]
        return None


def request_length(buf: bytes) -> int | None:
    """Length of the RTU request at the start of buf (None: need more bytes, 0: unknown code)."""
    if len(buf) < 2:
        return None
    fc = buf[1]
    if fc in (3, 4, 6):
        return 8
    if fc == 16:
        return None if len(buf) < 7 else 9 + buf[6]
    return 0


class RtuStream:
    """Splits an RTU byte stream into requests, checks CRCs and answers through a RobotiqSim."""

    def __init__(self, sim: RobotiqSim):
        self.sim = sim
        self.buf = b""

    def feed(self, data: bytes) -> bytes:
        self.buf += data
        out = b""
        while True:
            n = request_length(self.buf)
            if n is None or len(self.buf) < (n or 1):
                break
            if n == 0:
                self.buf = self.buf[1:]          # resynchronise on garbage
                continue
            frame, rest = self.buf[:n], self.buf[n:]
            if struct.unpack("<H", frame[-2:])[0] != crc16(frame[:-2]):
                self.buf = self.buf[1:]
                continue
            self.buf = rest
            reply = self.sim.handle_frame(frame[:-2])
            if reply:
                out += reply
        return out


class PtyServer:
    """Serve the sim on a new pseudo-terminal; ``path`` is the device a client opens."""

    def __init__(self, sim: RobotiqSim):
        self.sim = sim
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self.master)
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="robotiq-pty")

    def start(self) -> "PtyServer":
        self._thread.start()
        return self

    def _run(self):
        stream = RtuStream(self.sim)
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.1)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                time.sleep(0.05)
                continue
            reply = stream.feed(data)
            if reply:
                os.write(self.master, reply)

    def close(self):
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpServer:
    """Serve the sim's RTU byte stream on TCP (a client opens ``socket://host:port``)."""

    def __init__(self, sim: RobotiqSim, host: str = "127.0.0.1", port: int = 0):
        self.sim = sim
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self.conns: set[socket.socket] = set()
        self._thread = threading.Thread(target=self._accept, daemon=True, name="robotiq-tcp")

    def start(self) -> "TcpServer":
        self._thread.start()
        return self

    def _accept(self):
        self.sock.settimeout(0.1)
        while not self._stop.is_set():
            try:
                c, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    def _serve(self, c: socket.socket):
        self.conns.add(c)
        stream = RtuStream(self.sim)
        try:
            while not self._stop.is_set():
                data = c.recv(4096)
                if not data:
                    return
                reply = stream.feed(data)
                if reply:
                    c.sendall(reply)
        except OSError:
            return
        finally:
            self.conns.discard(c)
            c.close()

    def drop_clients(self):
        for c in list(self.conns):
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self):
        self._stop.set()
        self.drop_clients()
        self.sock.close()
        self._thread.join(1.0)


_port = port_arg  # argparse type for ports


def main(argv: list[str] | None = None) -> int:
    """cellctl sim robotiq (--pty | --listen HOST:PORT | --tcp PORT) [--object-width MM]."""
    ap = argparse.ArgumentParser(prog="cellctl sim robotiq", description="fake Robotiq 2F-85 (Modbus RTU)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--pty", action="store_true", help="make a pseudo-terminal and print its path")
    g.add_argument("--listen", metavar="HOST:PORT", help="serve the RTU stream on TCP (port 0 = free)")
    g.add_argument("--tcp", type=_port, metavar="PORT", help="same as --listen 127.0.0.1:PORT")
    ap.add_argument("--device-id", type=int, default=9)
    ap.add_argument("--object-width", type=float, default=None, metavar="MM",
                    help="an object of this width between the fingers (none: fingers close fully)")
    ap.add_argument("--activation-time", type=float, default=0.5, help="s the activation takes")
    args = ap.parse_args(argv)
    if args.object_width is not None and not 0 <= args.object_width <= STROKE_MM:
        print(f"--object-width must be within 0..{STROKE_MM:g} mm", file=sys.stderr)
        return 2
    sim = RobotiqSim(args.device_id, args.object_width, args.activation_time)
    if args.pty:
        srv = PtyServer(sim).start()
        print(f"PTY {srv.path}", flush=True)
    else:
        host, port = "127.0.0.1", args.tcp
        if args.listen:
            host, _, p = args.listen.rpartition(":")
            try:
                port = _port(p)
            except argparse.ArgumentTypeError:
                print(f"--listen wants HOST:PORT with a port 0..65535, got {args.listen!r}", file=sys.stderr)
                return 2
        try:
            srv = TcpServer(sim, host or "127.0.0.1", port).start()
        except OSError as e:
            print(f"cannot listen on {host}:{port}: {e.strerror}", file=sys.stderr)
            return 2
        print(f"PORT {srv.port}", flush=True)
    return serve_until_signalled(srv.close)


if __name__ == "__main__":
    sys.exit(main())
