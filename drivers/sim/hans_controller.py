"""Fake Han's controller: the ASCII TCP command protocol (port 10003) with one or two arms,
trapezoidal motion timing, controller states, error replies and fault injection.

Kinematics: a 6R arm with Elfin-like dimensions (standard DH, metres), forward kinematics in
closed form and inverse kinematics by least squares seeded with the reference joints. Linear
moves interpolate the tool pose (straight line + slerp); joint moves interpolate the joints.

Fault injection (sim only, same socket): ``SimFault,<rbtID>,<kind>[,<code>],;`` with kind
``estop`` / ``estop_release`` / ``guard`` / ``guard_release`` / ``error`` (optional code) /
``drop`` (close every client connection) / ``hang`` (stop answering until restarted) /
``collision``. E-stop and guard act on the whole box (both arms); an error on one arm.
``SimState,<rbtID>,;`` returns the arm's joints, pose and command count (for tests).
"""
from __future__ import annotations

import argparse
import logging
import math
import socket
import socketserver
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation, Slerp

from cellctl.drivers.sim.simcli import port_arg, serve_until_signalled
from cellctl.drivers.robot import hans as H
from cellctl.geometry import T_to_hans_pose, hans_pose_to_T, inv_T

log = logging.getLogger(__name__)

# standard DH (a, alpha, d) of an Elfin-like 6R arm, metres / radians
DH_A = np.array([0.0, -0.40, -0.38, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
DH_D = np.array([0.20, 0.0, 0.0, 0.13, 0.11, 0.10])
JOINT_LIMIT_DEG = np.array([360.0, 360.0, 160.0, 360.0, 360.0, 360.0])
HOME_DEG = np.array([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
ROT_SPEED_DEG = 90.0     # orientation speed / accel used to time linear moves, deg/s, deg/s^2
ROT_ACCEL_DEG = 180.0


def fk(q_rad) -> np.ndarray:
    """Flange pose T_base_flange (metres) for joints q (radians)."""
    T = np.eye(4)
    for a, al, d, th in zip(DH_A, DH_ALPHA, DH_D, q_rad):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d], [0, 0, 0, 1.0]])
    return T


def reach_bound(a, d) -> tuple[np.ndarray, float]:
    """(shoulder point, upper bound of the flange's distance from it) for a standard-DH 6R arm."""
    a, d = np.abs(np.asarray(a, float)), np.abs(np.asarray(d, float))
    return np.array([0.0, 0.0, float(d[0])]), float(a[1:].sum() + d[1:].sum())


def ik(T_goal: np.ndarray, q_seed_rad, fk_fn=None, reach=None) -> np.ndarray | None:
    """Joints (radians) reaching T_goal, nearest the seed; None when out of reach. ``fk_fn``
    (joints -> 4x4) and ``reach`` (reach_bound) default to this arm's."""
    fk_fn = fk_fn or fk
    R_goal, p_goal = T_goal[:3, :3], T_goal[:3, 3]
    shoulder, bound = reach or reach_bound(DH_A, DH_D)
    if np.linalg.norm(p_goal - shoulder) > bound:
        return None

    def resid(q):
        T = fk_fn(q)
        E = R_goal @ T[:3, :3].T
        dr = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        return np.concatenate([T[:3, 3] - p_goal, 0.2 * dr])

    seed = np.asarray(q_seed_rad, dtype=float)
    for s in (seed, seed + np.radians([0, -15, 20, -10, 10, 0])):
        r = least_squares(resid, s, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=60)
        T = fk_fn(r.x)
        if (np.linalg.norm(T[:3, 3] - p_goal) < 1e-5
                and np.linalg.norm(T[:3, :3] - R_goal) < 1e-5):
            # keep each joint within half a turn of the seed
            return s + (r.x - s + math.pi) % (2 * math.pi) - math.pi
    return None


def trapezoid_time(dist: float, v: float, a: float) -> float:
    """Duration (s) of a rest-to-rest trapezoidal profile over dist with speed v and accel a."""
    if dist <= 0:
        return 0.0
    if dist <= v * v / a:
        return 2.0 * math.sqrt(dist / a)
    return dist / v + v / a


def trapezoid_fraction(t: float, T: float, ratio_accel: float) -> float:
    """Fraction of path done at time t of a trapezoid of duration T whose accel phase lasts
    ratio_accel * T (0 < ratio <= 0.5)."""
    if T <= 0 or t >= T:
        return 1.0
    if t <= 0:
        return 0.0
    ta = ratio_accel * T
    # distance normalised: peak speed vp with vp * (T - ta) = 1
    vp = 1.0 / (T - ta)
    a = vp / ta
    if t < ta:
        return 0.5 * a * t * t
    if t < T - ta:
        return 0.5 * a * ta * ta + vp * (t - ta)
    r = T - t
    return 1.0 - 0.5 * a * r * r


@dataclass
class Motion:
    kind: str                       # "joint" | "linear"
    t0: float
    duration: float
    accel_ratio: float
    q0: np.ndarray                  # deg
    q1: np.ndarray
    T0: np.ndarray                  # flange pose in base at start / end (m)
    T1: np.ndarray
    vel: float
    acc: float


@dataclass
class Arm:
    rid: int
    q: np.ndarray = field(default_factory=lambda: HOME_DEG.copy())   # deg
    enabled: bool = False
    error_code: int = 0
    error_axis: int = 0
    collision: bool = False
    paused: bool = False
    motion: Motion | None = None
    held: tuple | None = None      # (kind, target q deg, T1, vel, acc) of an interrupted motion
    commands: int = 0               # motion commands accepted
    requested: list = field(default_factory=list)   # flange targets T_base (m) of every WayPoint received
    last_target: np.ndarray | None = None


class HansControllerSim:
    """Controller state shared by all client connections (thread-safe)."""

    TCPS = {"TCP": np.eye(4), "Flange": np.eye(4)}
    UCSS = {"Base": np.eye(4)}

    def __init__(self, arms: int = 1, speed_scale: float = 1.0):
        self.lock = threading.RLock()
        self.arms = [Arm(i) for i in range(arms)]
        self.box_connected = False
        self.electrified = False
        self.master_started = False
        self.estop = False
        self.guard = False
        self.hang = threading.Event()
        self.speed_scale = speed_scale
        self.clients: set[socket.socket] = set()
        self.log: list[str] = []

    # ------------------------------------------------------------ motion model
    def _update(self, arm: Arm, now: float | None = None) -> None:
        m = arm.motion
        if m is None:
            return
        now = time.monotonic() if now is None else now
        s = trapezoid_fraction((now - m.t0) * self.speed_scale, m.duration, m.accel_ratio)
        arm.q = m.q0 + s * (m.q1 - m.q0)
        if s >= 1.0:
            arm.q = m.q1.copy()
            arm.motion = None

    def _freeze(self, arm: Arm) -> None:
        m = arm.motion
        if m is not None and m.kind == "linear":
            # joints on the straight line where the tool stopped
            T = self.pose_of(arm)
            self._update(arm)
            q = ik(T, np.radians(arm.q))
            if q is not None:
                arm.q = np.degrees(q)
        else:
            self._update(arm)
        arm.motion = None

    def pose_of(self, arm: Arm, tcp=np.eye(4), ucs=np.eye(4)) -> np.ndarray:
        m = arm.motion
        if m is not None and m.kind == "linear":
            s = trapezoid_fraction((time.monotonic() - m.t0) * self.speed_scale, m.duration, m.accel_ratio)
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([m.T0[:3, :3], m.T1[:3, :3]])))
            T = np.eye(4)
            T[:3, :3] = slerp([min(s, 1.0)]).as_matrix()[0]
            T[:3, 3] = m.T0[:3, 3] + s * (m.T1[:3, 3] - m.T0[:3, 3])
            return inv_T(ucs) @ T @ tcp
        return inv_T(ucs) @ fk(np.radians(arm.q)) @ tcp

    def fsm(self, arm: Arm) -> int:
        self._update(arm)
        if self.estop:
            return H.FSM_EMERGENCY_STOP
        if self.guard:
            return H.FSM_SAFETY_GUARD
        if arm.collision:
            return H.FSM_COLLISION_STOP
        if arm.error_code:
            return H.FSM_ERROR
        if not arm.enabled:
            return H.FSM_DISABLE
        if arm.paused:
            return H.FSM_HOLDING
        if arm.motion is not None:
            return H.FSM_MOVING
        return H.FSM_STANDBY

    def _start(self, arm: Arm, kind: str, q1_deg, T1, vel: float, acc: float) -> None:
        q0 = arm.q.copy()
        T0 = fk(np.radians(q0))
        if kind == "joint":
            dist = float(np.max(np.abs(q1_deg - q0)))
            dur = trapezoid_time(dist, vel, acc)
            ta = min(vel / acc, dur / 2) if dur > 0 else 0.0
        else:
            dlin = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])) * 1000.0
            dang = math.degrees(Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).magnitude())
            t_lin, t_rot = trapezoid_time(dlin, vel, acc), trapezoid_time(dang, ROT_SPEED_DEG, ROT_ACCEL_DEG)
            if t_lin >= t_rot:
                dur, ta = t_lin, (min(vel / acc, t_lin / 2) if t_lin > 0 else 0.0)
            else:
                dur, ta = t_rot, min(ROT_SPEED_DEG / ROT_ACCEL_DEG, t_rot / 2)
        ratio = (ta / dur) if dur > 0 else 0.5
        arm.motion = Motion(kind, time.monotonic(), dur, max(min(ratio, 0.5), 1e-6), q0, np.asarray(q1_deg, float),
                            T0, T1, vel, acc)
        arm.last_target = np.asarray(q1_deg, float)
        arm.commands += 1

    # ------------------------------------------------------------ commands
    def handle(self, line: str) -> str | None:
        """One request (without the trailing ';') -> reply (with ';'), or None to stay silent."""
        parts = [p.strip() for p in line.strip().split(",")]
        if parts and parts[-1] == "":
            parts.pop()
        if not parts or not parts[0]:
            return None
        cmd, args = parts[0], parts[1:]
        fn = getattr(self, "cmd_" + cmd, None)
        if fn is None:
            return "errorcmd;"
        with self.lock:
            self.log.append(cmd)
            try:
                vals = fn(args)
            except _Fail as f:
                return f"{cmd},Fail,{f.code},;"
        body = ",".join([cmd, "OK"] + [_fmt(v) for v in vals])
        return body + ",;"

    def _arm(self, args) -> Arm:
        try:
            rid = int(args[0])
        except (IndexError, ValueError):
            raise _Fail(H.ERR_BAD_PARAMETERS) from None
        if not 0 <= rid < len(self.arms):
            raise _Fail(H.ERR_BAD_ROBOT_ID)
        return self.arms[rid]

    @staticmethod
    def _floats(args, n: int) -> list[float]:
        if len(args) < n:
            raise _Fail(H.ERR_BAD_PARAMETERS)
        try:
            v = [float(x) for x in args[:n]]
        except ValueError:
            raise _Fail(H.ERR_BAD_PARAMETERS) from None
        if not all(math.isfinite(x) for x in v):
            raise _Fail(H.ERR_BAD_PARAMETERS)
        return v

    def _require_box(self, *, electrified: bool = False, master: bool = False) -> None:
        """Fail unless the box is connected (and electrified, and its master started, when asked),
        checked in that order."""
        if not self.box_connected:
            raise _Fail(H.ERR_BOX_NOT_CONNECTED)
        if (electrified or master) and not self.electrified:
            raise _Fail(H.ERR_NOT_ELECTRIFIED)
        if master and not self.master_started:
            raise _Fail(H.ERR_MASTER_NOT_STARTED)

    def _freeze_all(self, *, disable: bool) -> None:
        """Stop every arm where it is (and disable its servos when ``disable``)."""
        for a in self.arms:
            self._freeze(a)
            if disable:
                a.enabled = False

    # box level
    def cmd_ConnectToBox(self, args):
        self.box_connected = True
        return []

    def cmd_Electrify(self, args):
        self._require_box()
        if self.electrified:
            raise _Fail(H.ERR_ALREADY_ELECTRIFIED)
        self.electrified = True
        return []

    def cmd_BlackOut(self, args):
        self.electrified = self.master_started = False
        self._freeze_all(disable=True)
        return []

    def cmd_StartMaster(self, args):
        self._require_box(electrified=True)
        if self.master_started:
            raise _Fail(H.ERR_ALREADY_STARTED)
        self.master_started = True
        return []

    # arm level
    def cmd_GrpReset(self, args):
        arm = self._arm(args)
        if self.estop:
            raise _Fail(H.ERR_EMERGENCY_STOP)
        arm.error_code = arm.error_axis = 0
        arm.collision = False
        return []

    def cmd_GrpPowerOn(self, args):
        arm = self._arm(args)
        self._require_box(master=True)
        if self.estop:
            raise _Fail(H.ERR_EMERGENCY_STOP)
        if self.guard:
            raise _Fail(H.ERR_SAFETY_GUARD)
        if arm.error_code or arm.collision:
            raise _Fail(H.ERR_IN_ERROR)
        arm.enabled = True
        return []

    def cmd_GrpPowerOff(self, args):
        arm = self._arm(args)
        self._freeze(arm)
        arm.enabled = False
        return []

    def cmd_GrpStop(self, args):
        arm = self._arm(args)
        self._freeze(arm)
        arm.paused = False
        arm.held = None
        return []

    def cmd_GrpInterrupt(self, args):
        arm = self._arm(args)
        if arm.motion is not None:
            m = arm.motion
            self._freeze(arm)
            arm.held = (m.kind, m.q1, m.T1, m.vel, m.acc)
        arm.paused = True
        return []

    def cmd_GrpContinue(self, args):
        arm = self._arm(args)
        if arm.paused and arm.held is not None and self.fsm(arm) == H.FSM_HOLDING:
            kind, q1, T1, vel, acc = arm.held
            arm.paused = False
            arm.held = None
            self._start(arm, kind, q1, T1, vel, acc)
            arm.commands -= 1
        arm.paused = False
        return []

    def cmd_ReadCurFSM(self, args):
        arm = self._arm(args)
        f = self.fsm(arm)
        return [f, H.FSM_NAMES.get(f, "")]

    def cmd_ReadRobotState(self, args):
        arm = self._arm(args)
        f = self.fsm(arm)
        moving = int(f == H.FSM_MOVING)
        in_pos = int(arm.motion is None and (arm.last_target is None or
                                             float(np.max(np.abs(arm.q - arm.last_target))) < 1e-6))
        return [moving, int(arm.enabled), int(bool(arm.error_code) or arm.collision), arm.error_code,
                arm.error_axis, int(arm.enabled), int(arm.paused), int(self.estop), int(self.guard),
                int(self.electrified), int(self.box_connected), int(arm.motion is None), in_pos]

    def cmd_ReadActPos(self, args):
        arm = self._arm(args)
        self._update(arm)
        pose = T_to_hans_pose(self.pose_of(arm))
        return [*arm.q, *pose, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]

    def cmd_ReadActACS(self, args):
        arm = self._arm(args)
        self._update(arm)
        return list(arm.q)

    def cmd_ReadActPCS(self, args):
        arm = self._arm(args)
        return T_to_hans_pose(self.pose_of(arm))

    def cmd_ACS2PCS(self, args):
        self._arm(args)
        v = self._floats(args[1:], 18)
        tcp, ucs = hans_pose_to_T(v[6:12]), hans_pose_to_T(v[12:18])
        return T_to_hans_pose(inv_T(ucs) @ fk(np.radians(v[:6])) @ tcp)

    def cmd_PCS2ACS(self, args):
        self._arm(args)
        v = self._floats(args[1:], 24)
        tcp, ucs = hans_pose_to_T(v[12:18]), hans_pose_to_T(v[18:24])
        q = ik(ucs @ hans_pose_to_T(v[:6]) @ inv_T(tcp), np.radians(v[6:12]))
        if q is None:
            raise _Fail(H.ERR_UNREACHABLE)
        return list(np.degrees(q))

    def cmd_WayPoint(self, args):
        arm = self._arm(args)
        rest = args[1:]
        if len(rest) < 22:
            raise _Fail(H.ERR_BAD_PARAMETERS)
        pose = self._floats(rest[0:6], 6)
        qref = self._floats(rest[6:12], 6)
        tcp_name, ucs_name = rest[12], rest[13]
        vel, acc, radius = self._floats(rest[14:17], 3)
        try:
            move_type, use_joint = int(rest[17]), int(rest[18])
        except ValueError:
            raise _Fail(H.ERR_BAD_PARAMETERS) from None
        if tcp_name not in self.TCPS or ucs_name not in self.UCSS:
            raise _Fail(H.ERR_UNKNOWN_FRAME)
        if vel <= 0 or acc <= 0 or radius < 0 or move_type not in (0, 1):
            raise _Fail(H.ERR_BAD_PARAMETERS)
        f = self.fsm(arm)
        refusals = {H.FSM_EMERGENCY_STOP: H.ERR_EMERGENCY_STOP, H.FSM_SAFETY_GUARD: H.ERR_SAFETY_GUARD,
                    H.FSM_ERROR: H.ERR_IN_ERROR, H.FSM_COLLISION_STOP: H.ERR_IN_ERROR,
                    H.FSM_DISABLE: H.ERR_NOT_ENABLED, H.FSM_MOVING: H.ERR_BUSY, H.FSM_HOLDING: H.ERR_BUSY}
        if f in refusals:
            raise _Fail(refusals[f])
        tcp, ucs = self.TCPS[tcp_name], self.UCSS[ucs_name]
        if move_type == 0 and use_joint == 1:
            q1 = np.asarray(qref)
            arm.requested.append(fk(np.radians(q1)))
            if np.any(np.abs(q1) > JOINT_LIMIT_DEG):
                raise _Fail(H.ERR_JOINT_LIMIT)
            self._start(arm, "joint", q1, fk(np.radians(q1)), vel, acc)
            return []
        T1 = ucs @ hans_pose_to_T(pose) @ inv_T(tcp)
        arm.requested.append(T1.copy())
        q = ik(T1, np.radians(qref if move_type == 0 else arm.q))
        if q is None:
            raise _Fail(H.ERR_UNREACHABLE)
        q1 = np.degrees(q)
        if np.any(np.abs(q1) > JOINT_LIMIT_DEG):
            raise _Fail(H.ERR_JOINT_LIMIT)
        self._start(arm, "joint" if move_type == 0 else "linear", q1, T1, vel, acc)
        return []

    # sim-only
    def cmd_SimState(self, args):
        arm = self._arm(args)
        self._update(arm)
        return [*arm.q, *T_to_hans_pose(self.pose_of(arm)), arm.commands]

    def cmd_SimFault(self, args):
        arm = self._arm(args)
        kind = args[1] if len(args) > 1 else ""
        if kind == "estop":
            self.estop = True
            self._freeze_all(disable=True)
        elif kind == "estop_release":
            self.estop = False
        elif kind == "guard":
            self.guard = True
            self._freeze_all(disable=False)
        elif kind == "guard_release":
            self.guard = False
        elif kind == "error":
            self._freeze(arm)
            arm.error_code = int(args[2]) if len(args) > 2 else 10053
            arm.error_axis = int(args[3]) if len(args) > 3 else 0
            arm.enabled = False
        elif kind == "collision":
            self._freeze(arm)
            arm.collision = True
        elif kind == "drop":
            threading.Timer(0.01, self.drop_clients).start()
        elif kind == "hang":
            self.hang.set()
        else:
            raise _Fail(H.ERR_BAD_PARAMETERS)
        return []

    def drop_clients(self):
        for s in list(self.clients):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class _Fail(Exception):
    def __init__(self, code: int):
        self.code = code


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.6f}"


class HansServer:
    """TCP server around a HansControllerSim; start() runs it in a background thread."""

    def __init__(self, sim: HansControllerSim, host: str = "127.0.0.1", port: int = 0):
        self.sim = sim
        outer = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self):
                sock = self.request
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                outer.sim.clients.add(sock)
                buf = b""
                try:
                    while True:
                        chunk = sock.recv(4096)
                        if not chunk:
                            return
                        buf += chunk
                        while b";" in buf:
                            line, _, buf = buf.partition(b";")
                            if outer.sim.hang.is_set():
                                continue
                            reply = outer.sim.handle(line.decode("ascii", "replace"))
                            if reply is not None and not outer.sim.hang.is_set():
                                sock.sendall(reply.encode("ascii"))
                except OSError:
                    return
                finally:
                    outer.sim.clients.discard(sock)

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True

        self.server = Server((host, port), Handler)
        self.port = self.server.server_address[1]
        self._thread: threading.Thread | None = None

    def start(self) -> "HansServer":
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.1},
                                        daemon=True, name="hans-sim")
        self._thread.start()
        return self

    def close(self):
        self.server.shutdown()
        self.sim.drop_clients()
        self.server.server_close()


_port = port_arg  # argparse type for ports


def main(argv: list[str] | None = None) -> int:
    """cellctl sim hans [--host H] [--port P] [--arms 1|2]: run the fake controller in the foreground."""
    ap = argparse.ArgumentParser(prog="cellctl sim hans", description="fake Han's controller (TCP 10003 protocol)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=_port, default=10003, help="TCP port; 0 picks a free one")
    ap.add_argument("--arms", type=int, choices=(1, 2), default=1, help="2 for a dual-arm S30 box")
    ap.add_argument("--speed-scale", type=float, default=1.0, help="simulated time runs this much faster")
    args = ap.parse_args(argv)
    if not args.speed_scale > 0:
        print("--speed-scale must be > 0", file=sys.stderr)
        return 2
    try:
        srv = HansServer(HansControllerSim(args.arms, args.speed_scale), args.host, args.port).start()
    except OSError as e:
        print(f"cannot listen on {args.host}:{args.port}: {e.strerror}", file=sys.stderr)
        return 2
    print(f"PORT {srv.port}", flush=True)
    return serve_until_signalled(srv.close)


if __name__ == "__main__":
    sys.exit(main())
