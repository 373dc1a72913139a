"""Universal Robots driver through the ur-rtde package (RTDE receive / control / IO interfaces).

Processes and threads: the RTDEControlInterface and RTDEIOInterface (not thread-safe) live in a
control worker, a child process driven by one control thread of this driver through a JSON-lines
pipe. ur-rtde 1.6.5's constructors hold the GIL and block forever on a silent peer, and its control
interface reconnects by itself from its reader thread after a dropped link (two readers on one socket,
sometimes std::terminate); in a child process all of that ends with a kill, never taking the cell
controller down. The RTDEReceiveInterface stays in this process, so state and safety are read without
any round trip: moves are sent asynchronously and watched at the RTDE period, so a protective stop,
e-stop or lost link fails the move within one period and ``stop()`` from any thread takes effect at
once. A monitor thread watches the link (stale data -> worker killed, receive interface rebuilt with
backoff) and, only if configured, unlocks protective stops (never before 5 s, a limited number of
times, script re-uploaded afterwards). E-stops are never cleared remotely.

Each connection is preceded by a probe of the dashboard, RTDE and script ports with plain sockets and
a timeout (DeviceUnavailable when the controller does not answer).

Units: metres, radians, seconds; poses cross this boundary as 4x4 T_base_tool.
"""
from __future__ import annotations

import logging
import math
import queue
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from cellctl.config import URConfig, WorkspaceConfig
from cellctl.drivers.base import SafetyState
from cellctl.drivers.sim import ur_kinematics as K
from cellctl.errors import DeviceError, DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.geometry import T_to_ur_pose, inv_T, rotation_angle, ur_pose_to_T
from cellctl.safety import check_target

log = logging.getLogger(__name__)

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003
ROBOT_RUNNING = 7
RUNTIME_PLAYING = 2
SAFETY_BIT_NAMES = {2: "protective stop", 3: "recovery", 4: "safeguard stop", 5: "system emergency stop",
                    6: "robot emergency stop", 7: "emergency stop", 8: "safety violation", 9: "safety fault",
                    10: "stopped due to safety"}
RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "actual_TCP_speed", "robot_mode",
                     "safety_mode", "safety_status_bits", "robot_status_bits", "runtime_state",
                     "actual_digital_input_bits", "actual_digital_output_bits", "speed_scaling"]


def _keep_forever(obj) -> None:
    """Never destroy obj: a ur-rtde receive interface whose link died must not be disconnected (its
    destructor does that), since 1.6.5 then segfaults or blocks. A few kB leaked per lost link."""
    import ctypes
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


class MotionStopped(DeviceError):
    """A move ended before its target because stop() was called."""


# ---------------------------------------------------------------- small helpers
def safety_from_bits(bits: int) -> SafetyState:
    """SafetyState from RTDE safety_status_bits."""
    if bits & ((1 << 5) | (1 << 6) | (1 << 7)):
        return SafetyState.ESTOP
    if bits & (1 << 2):
        return SafetyState.PROTECTIVE_STOP
    if bits & (1 << 4):
        return SafetyState.SAFEGUARD_STOP
    if bits & ((1 << 8) | (1 << 9) | (1 << 3)):
        return SafetyState.FAULT
    if bits & (1 << 1):
        return SafetyState.REDUCED
    return SafetyState.NORMAL


def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("connection closed")
        buf += chunk
    return buf


def probe_controller(host: str, timeout: float) -> tuple[int, int]:
    """Check that the dashboard greets and RTDE answers a protocol request within ``timeout`` s.

    Returns the controller version (major, minor). Raises DeviceUnavailable otherwise."""
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout) as s:
            s.settimeout(max(0.05, deadline - time.monotonic()))
            greeting = s.recv(256)
            if not greeting:
                raise DeviceUnavailable(f"UR dashboard at {host} closed the connection")
        with socket.create_connection((host, RTDE_PORT), timeout=max(0.05, deadline - time.monotonic())) as s:
            s.settimeout(max(0.05, deadline - time.monotonic()))
            s.sendall(struct.pack(">HBH", 5, 86, 2))
            size, ptype = struct.unpack(">HB", _recv_exact(s, 3))
            _recv_exact(s, size - 3)
            s.sendall(struct.pack(">HB", 3, 118))
            size, ptype = struct.unpack(">HB", _recv_exact(s, 3))
            body = _recv_exact(s, size - 3)
            major, minor = struct.unpack(">II", body[:8]) if ptype == 118 and len(body) >= 8 else (0, 0)
        with socket.create_connection((host, SCRIPT_PORT), timeout=max(0.05, deadline - time.monotonic())):
            pass
    except DeviceUnavailable:
        raise
    except socket.timeout:
        raise DeviceUnavailable(f"UR controller at {host} did not answer within {timeout:.1f} s") from None
    except (OSError, ConnectionError, struct.error) as e:
        raise DeviceUnavailable(f"UR controller at {host} unreachable: {e}") from None
    return major, minor


class Dashboard:
    """Minimal dashboard-server client (port 29999): one command line, one reply line, with timeouts."""

    def __init__(self, host: str, timeout: float = 3.0):
        self.host, self.timeout = host, timeout
        self._sock: socket.socket | None = None
        self._f = None
        self._lock = threading.Lock()

    def _connect(self) -> None:
        self._sock = socket.create_connection((self.host, DASHBOARD_PORT), timeout=self.timeout)
        self._f = self._sock.makefile("rb")
        self._f.readline()      # greeting

    def call(self, cmd: str) -> str:
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._connect()
                    self._sock.sendall((cmd + "\n").encode())
                    line = self._f.readline()
                    if not line:
                        raise ConnectionError("dashboard closed the connection")
                    return line.decode(errors="replace").strip()
                except (OSError, ConnectionError) as e:
                    self.close_locked()
                    if attempt:
                        raise DeviceUnavailable(f"UR dashboard at {self.host}: {e}") from None
        raise AssertionError("unreachable")

    def close_locked(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock, self._f = None, None

    def close(self) -> None:
        with self._lock:
            self.close_locked()


# The control worker: RTDEControlInterface and RTDEIOInterface live in a child process, so that a
# constructor blocked on a silent peer, ur-rtde's own reconnect loop after a dropped link, or an abort
# inside ur-rtde can be ended by killing the process, never taking the cell controller with it.
WORKER_CODE = r"""
import json, os, sys
proto = os.fdopen(os.dup(1), "w", buffering=1)
os.dup2(2, 1)                       # ur-rtde's own prints go to stderr, the protocol keeps stdout
import rtde_control, rtde_io
ctrl = io = None
for line in sys.stdin:
    req = json.loads(line)
    m, a = req["m"], req.get("a", [])
    try:
        if m == "connect":
            ctrl = rtde_control.RTDEControlInterface(a[0], a[1])
            io = rtde_io.RTDEIOInterface(a[0])
            r = True
        elif m.startswith("io."):
            r = getattr(io, m[3:])(*a)
        else:
            r = getattr(ctrl, m)(*a)
        out = {"id": req["id"], "ok": True, "r": r}
    except Exception as e:
        out = {"id": req["id"], "ok": False, "e": type(e).__name__ + ": " + str(e)}
    proto.write(json.dumps(out) + "\n")
os._exit(0)
"""


class _ControlWorker:
    """A child process owning the ur-rtde control and IO interfaces; one JSON request line, one reply."""

    def __init__(self, name: str, host: str, freq: float, connect_timeout: float):
        import subprocess
        import sys
        self.name = name
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER_CODE], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        self._replies: queue.Queue = queue.Queue()
        self._id = 0
        threading.Thread(target=self._read, name=f"{name}-worker-reader", daemon=True).start()
        try:
            self.call("connect", host, freq, timeout=connect_timeout + 15.0)
        except DeviceError:
            self.kill()
            raise

    def _read(self) -> None:
        import json
        for line in self.proc.stdout:
            try:
                self._replies.put(json.loads(line))
            except ValueError:
                continue
        self._replies.put(None)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def call(self, method: str, *args, timeout: float = 10.0):
        import json
        if not self.alive():
            raise DeviceUnavailable(f"{self.name}: control worker is not running")
        self._id += 1
        rid = self._id
        try:
            self.proc.stdin.write(json.dumps({"id": rid, "m": method, "a": list(args)}) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            self.kill()
            raise DeviceUnavailable(f"{self.name}: control worker is gone") from None
        t_end = time.monotonic() + timeout
        while True:
            try:
                rep = self._replies.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                self.kill()
                raise DeviceUnavailable(f"{self.name}: controller did not answer {method} within {timeout:.1f} s") from None
            if rep is None:
                self._replies.put(None)
                raise DeviceUnavailable(f"{self.name}: control worker ended during {method}")
            if rep.get("id") != rid:
                continue                    # a late reply to an earlier, timed-out call
            if not rep["ok"]:
                raise DeviceUnavailable(f"{self.name}: {method}: {rep['e']}")
            return rep["r"]

    def kill(self) -> None:
        if self.alive():
            try:
                self.proc.kill()
                self.proc.wait(2.0)
            except Exception:  # already gone
                pass


class _Proxy:
    """Calls methods of the worker's control ("") or IO ("io.") interface by name."""

    def __init__(self, worker: _ControlWorker, prefix: str = ""):
        self._w, self._prefix = worker, prefix

    def __getattr__(self, name):
        def call(*args, timeout: float = 10.0):
            return self._w.call(self._prefix + name, *args, timeout=timeout)
        return call


@dataclass(order=True)
class _Job:
    priority: int
    seq: int
    fn: object = field(compare=False)
    done: threading.Event = field(compare=False, default_factory=threading.Event)
    result: object = field(compare=False, default=None)
    error: BaseException | None = field(compare=False, default=None)
    gen: int = field(compare=False, default=0)


# ---------------------------------------------------------------- the driver
class URRobot:
    """UR arm over RTDE. ``cfg`` is a URConfig; ``workspace`` (WorkspaceConfig) bounds every target."""

    def __init__(self, name: str, cfg: URConfig, workspace: WorkspaceConfig | None = None):
        self.name, self.cfg = name, cfg
        self.workspace = workspace
        self.model = K.model(cfg.model)
        self.T_flange_tcp = ur_pose_to_T(cfg.tcp_offset)
        self._rcv = None
        self._ctrl = None
        self._io = None
        self._worker: _ControlWorker | None = None
        self._dash = Dashboard(cfg.host, timeout=min(cfg.connect_timeout, 5.0))
        self._jobs: queue.PriorityQueue[_Job] = queue.PriorityQueue()
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._stop_gen = 0
        self._stop_evt = threading.Event()
        self._ctrl_thread: threading.Thread | None = None
        self._mon_thread: threading.Thread | None = None
        self._running = threading.Event()
        self._moving = threading.Event()
        self._pending_moves = 0
        self._move_error: BaseException | None = None
        self._move_done = threading.Event()
        self._move_done.set()
        self._link_ok = False
        self._reconnecting = False
        self._version = (0, 0)
        self._period = 1.0 / (cfg.frequency or (500.0 if cfg.model.endswith("e") else 125.0))
        self._protective_seen: float | None = None
        self._auto_unlocks = 0
        self._reconnects = 0
        self._last_ts = (None, 0.0)
        self._shutdown_done = False
        self._identity: dict = {}
        self._lock = threading.RLock()

    # ------------------------------------------------------------ connection
    def _make_receive(self):
        import rtde_receive
        probe_controller(self.cfg.host, self.cfg.connect_timeout)
        freq = 1.0 / self._period
        try:
            return rtde_receive.RTDEReceiveInterface(self.cfg.host, freq, RECEIVE_VARIABLES)
        except RuntimeError as e:
            raise DeviceUnavailable(f"RTDE receive at {self.cfg.host}: {e}") from None

    def configure(self) -> None:
        """Connect the dashboard and the receive interface; check the arm's identity."""
        if self._rcv is not None:
            self.cleanup()
        self._version = probe_controller(self.cfg.host, self.cfg.connect_timeout)
        e_series = self._version[0] >= 5
        if e_series != self.cfg.model.endswith("e"):
            raise DeviceFault(f"{self.name}: controller version {self._version[0]}.{self._version[1]} does not match "
                              f"model {self.cfg.model} ({'e-Series' if e_series else 'CB3'} controller)")
        model_reply = self._dash.call("get robot model")
        family = self.cfg.model.rstrip("e").upper()
        if model_reply.upper().startswith("UR") and model_reply.upper().rstrip("E") != family:
            raise DeviceFault(f"{self.name}: controller reports robot model {model_reply!r}, config says {self.cfg.model}")
        self._identity = {"model": model_reply, "serial": self._dash.call("get serial number"),
                          "polyscope": self._dash.call("PolyscopeVersion")}
        if self.cfg.frequency is None:
            self._period = 1.0 / (500.0 if e_series else 125.0)
        self._rcv = self._make_receive()
        self._link_ok = True
        self._last_ts = (self._rcv.getTimestamp(), time.monotonic())
        log.info("%s: connected to %s %s (%s)", self.name, self._identity["model"], self._identity["serial"],
                 self._identity["polyscope"])

    def activate(self) -> None:
        """Power on and release brakes if needed (never in a safety stop), start the control thread,
        upload the control script, set TCP offset and payload."""
        if self._rcv is None:
            self.configure()
        st = self.safety()
        if st in (SafetyState.ESTOP, SafetyState.FAULT):
            raise DeviceFault(f"{self.name}: robot is in {st.value}; clear it at the pendant first")
        if self._rcv.getRobotMode() != ROBOT_RUNNING and st.motion_allowed:
            self._power_up()
        self._running.set()
        if self._ctrl_thread is None or not self._ctrl_thread.is_alive():
            self._ctrl_thread = threading.Thread(target=self._control_loop, name=f"{self.name}-control", daemon=True)
            self._ctrl_thread.start()
        self._call(self._connect_control, timeout=self.cfg.connect_timeout + 15.0)
        if self._mon_thread is None or not self._mon_thread.is_alive():
            self._mon_thread = threading.Thread(target=self._monitor_loop, name=f"{self.name}-monitor", daemon=True)
            self._mon_thread.start()

    def _power_up(self) -> None:
        self._dash.call("power on")
        self._wait_mode({4, 5, 7}, 15.0)
        self._dash.call("brake release")
        self._wait_mode({ROBOT_RUNNING}, 15.0)

    def _wait_mode(self, modes: set[int], timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self._rcv.getRobotMode() in modes:
                return
            time.sleep(0.05)
        raise DeviceUnavailable(f"{self.name}: robot mode {self._rcv.getRobotMode()} did not reach {sorted(modes)}")

    def _connect_control(self) -> None:
        """(control thread) Start a control worker (control + IO interfaces), set TCP and payload."""
        self._drop_control()
        probe_controller(self.cfg.host, self.cfg.connect_timeout)
        if not self.safety().motion_allowed or self._rcv.getRobotMode() != ROBOT_RUNNING:
            raise DeviceUnavailable(f"{self.name}: robot not ready for the control script "
                                    f"(mode {self._rcv.getRobotMode()}, safety {self.safety().value})")
        self._worker = _ControlWorker(self.name, self.cfg.host, 1.0 / self._period, self.cfg.connect_timeout)
        self._ctrl, self._io = _Proxy(self._worker), _Proxy(self._worker, "io.")
        if not self._ctrl.setTcp(list(self.cfg.tcp_offset)):
            raise DeviceFault(f"{self.name}: controller refused the TCP offset")
        if self.cfg.payload_kg > 0 and not self._ctrl.setPayload(self.cfg.payload_kg, [0.0, 0.0, 0.0]):
            raise DeviceFault(f"{self.name}: controller refused the payload")

    def _drop_control(self) -> None:
        """End the control worker (killing it is safe whatever state ur-rtde is in)."""
        w, self._worker = self._worker, None
        self._ctrl, self._io = None, None
        if w is not None:
            w.kill()

    def deactivate(self) -> None:
        """Stop motion and the control script; keep monitoring."""
        self.stop()
        if self._ctrl_thread is not None and self._ctrl_thread.is_alive():
            try:
                self._call(self._stop_script, timeout=5.0)
            except DeviceError:
                pass
        self._running.clear()
        self._jobs.put(_Job(-10, 0, None))
        if self._ctrl_thread is not None:
            self._ctrl_thread.join(timeout=5.0)
        self._ctrl_thread = None

    def _stop_script(self) -> None:
        if self._ctrl is not None and self._link_ok:
            try:
                self._ctrl.stopScript(timeout=2.0)
            except DeviceError:
                pass
        self._drop_control()

    def cleanup(self) -> None:
        """Release the receive interface and the dashboard."""
        self._link_ok = False
        if self._rcv is not None:
            try:
                if self._rcv.isConnected() and self._rcv_advancing(0.2):
                    self._rcv.disconnect()
                else:
                    _keep_forever(self._rcv)
            except Exception:
                pass
        self._rcv = None
        self._dash.close()

    def shutdown(self) -> None:
        """Stop motion and release everything. Runs once, never raises."""
        if self._shutdown_done:
            return
        self._shutdown_done = True
        for step in (self.deactivate, self.cleanup):
            try:
                step()
            except Exception as e:  # shutdown must finish
                log.warning("%s: shutdown step %s failed: %s", self.name, step.__name__, e)
        self._mon_thread = None

    # ------------------------------------------------------------ state
    def _receive(self):
        if self._rcv is None or not self._link_ok:
            raise DeviceUnavailable(f"{self.name}: not connected to {self.cfg.host}")
        return self._rcv

    def tcp_pose(self) -> np.ndarray:
        """T_base_tool (4x4, metres) of the configured TCP."""
        return ur_pose_to_T(self._receive().getActualTCPPose())

    def joints(self) -> np.ndarray:
        """Joint positions, radians."""
        return np.asarray(self._receive().getActualQ(), dtype=float)

    def safety(self) -> SafetyState:
        return safety_from_bits(int(self._receive().getSafetyStatusBits()))

    def is_moving(self) -> bool:
        if self._moving.is_set() or self._pending_moves:
            return True
        try:
            return float(np.max(np.abs(self._receive().getActualQd()))) > 1e-3
        except DeviceError:
            return False

    def status(self) -> dict:
        st: dict = {"name": self.name, "type": "ur_rtde", "host": self.cfg.host, "model": self.cfg.model,
                    "connected": bool(self._link_ok), "moving": self._moving.is_set(),
                    "reconnects": self._reconnects, "auto_unlocks": self._auto_unlocks, **self._identity}
        try:
            r = self._receive()
            st.update({"safety": self.safety().value, "robot_mode": int(r.getRobotMode()),
                       "runtime_state": int(r.getRuntimeState()),
                       "tcp_pose": [round(v, 6) for v in r.getActualTCPPose()],
                       "joints": [round(v, 6) for v in r.getActualQ()]})
        except DeviceError as e:
            st["error"] = str(e)
        if self._move_error is not None:
            st["last_move_error"] = str(self._move_error)
        return st

    def motion_blocker(self) -> str | None:
        """Why motion is not allowed now, or None (robot RUNNING, safety NORMAL/REDUCED, program PLAYING)."""
        r = self._receive()
        bits = int(r.getSafetyStatusBits())
        stops = [n for b, n in SAFETY_BIT_NAMES.items() if bits & (1 << b)]
        if stops:
            return ", ".join(stops)
        if int(r.getSafetyMode()) not in (1, 2):
            return f"safety mode {int(r.getSafetyMode())}"
        if int(r.getRobotMode()) != ROBOT_RUNNING:
            return f"robot mode {int(r.getRobotMode())} (not RUNNING)"
        return None

    # ------------------------------------------------------------ control thread
    def _next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def _submit(self, fn, priority: int = 5) -> _Job:
        if self._ctrl_thread is None or not self._ctrl_thread.is_alive():
            raise DeviceUnavailable(f"{self.name}: not active (call activate())")
        job = _Job(priority, self._next_seq(), fn, gen=self._stop_gen)
        self._jobs.put(job)
        return job

    def _call(self, fn, timeout: float = 30.0):
        job = self._submit(fn)
        if not job.done.wait(timeout):
            raise DeviceUnavailable(f"{self.name}: control command timed out after {timeout:.0f} s")
        if job.error is not None:
            raise job.error
        return job.result

    def _control_loop(self) -> None:
        while self._running.is_set():
            try:
                job = self._jobs.get(timeout=0.1)
            except queue.Empty:
                continue
            if job.fn is None:
                continue
            try:
                job.result = job.fn()
            except BaseException as e:  # handed to the caller
                job.error = e
            job.done.set()
        self._stop_script()

    def _ensure_program(self) -> None:
        """(control thread) Make sure the control script runs: reconnect or re-upload when safe."""
        if self._worker is None or not self._worker.alive():
            self._connect_control()
            return
        if int(self._rcv.getRuntimeState()) != RUNTIME_PLAYING or not self._ctrl.isProgramRunning():
            if self.motion_blocker() is None:
                log.info("%s: control script not running; re-uploading", self.name)
                self._ctrl.reuploadScript()
                self._wait_playing(5.0)

    def _wait_playing(self, timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if int(self._rcv.getRuntimeState()) == RUNTIME_PLAYING and self._ctrl.isProgramRunning():
                return
            time.sleep(0.02)
        raise DeviceUnavailable(f"{self.name}: control script did not start")

    # ------------------------------------------------------------ motion
    def _check_speed(self, speed: float, accel: float, vmax: float, amax: float, unit: str) -> None:
        for what, v, cap in (("speed", speed, vmax), ("acceleration", accel, amax)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)) or v <= 0:
                raise MotionRefused(f"{self.name}: {what} must be a positive number, got {v!r}")
            if v > cap + 1e-12:
                raise MotionRefused(f"{self.name}: {what} {v:g} {unit if what == 'speed' else unit + '/s'} "
                                    f"over the cap {cap:g}")

    def _check_pose(self, T: np.ndarray) -> None:
        if self.workspace is not None:
            check_target(T, self.workspace)

    def _reachable(self, T_tcp: np.ndarray, q_ref) -> np.ndarray:
        q = K.ik_near(self.model, T_tcp @ inv_T(self.T_flange_tcp), q_ref)
        if q is None:
            p = T_tcp[:3, 3]
            raise MotionRefused(f"{self.name}: target [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}] m is out of reach "
                                f"of the {self.cfg.model} (no inverse-kinematics solution within joint limits)")
        return q

    def plan_l(self, T_base_tool) -> np.ndarray:
        """Check a linear move to T_base_tool (workspace, cone, reachability along the line); returns
        the joint solution at the target. Raises MotionRefused."""
        T = np.asarray(T_base_tool, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MotionRefused(f"{self.name}: target is not a finite 4x4 transform")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise MotionRefused(f"{self.name}: target rotation is not a proper rotation matrix")
        self._check_pose(T)
        T0 = self.tcp_pose()
        q = self.joints()
        from scipy.spatial.transform import Rotation, Slerp
        slerp = Slerp([0, 1], Rotation.from_matrix(np.stack([T0[:3, :3], T[:3, :3]])))
        for f in np.linspace(0, 1, 11)[1:]:
            Tf = np.eye(4)
            Tf[:3, :3] = slerp([f]).as_matrix()[0]
            Tf[:3, 3] = (1 - f) * T0[:3, 3] + f * T[:3, 3]
            if f < 1:
                self._check_pose_soft(Tf, T0)
            q = self._reachable(Tf, q)
        return q

    def _check_pose_soft(self, Tf, T0) -> None:
        """Intermediate path points: checked only when the start itself lies inside the workspace."""
        if self.workspace is None:
            return
        try:
            check_target(T0, self.workspace)
        except MotionRefused:
            return
        try:
            check_target(Tf, self.workspace)
        except MotionRefused as e:
            raise MotionRefused(f"{self.name}: path leaves the workspace: {e}") from None

    def plan_j(self, q) -> np.ndarray:
        """Check a joint move (finite values, joint limits, workspace at the target and along the way)."""
        try:
            q = np.asarray(q, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise MotionRefused(f"{self.name}: joint target must be 6 numbers (rad)") from None
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise MotionRefused(f"{self.name}: joint target must be 6 finite values (rad)")
        if not K.within_limits(self.model, q):
            raise MotionRefused(f"{self.name}: joint target outside joint limits "
                                f"[{self.model.joint_min:.2f}, {self.model.joint_max:.2f}] rad")
        T = K.fk(self.model, q) @ self.T_flange_tcp
        self._check_pose(T)
        q0 = self.joints()
        T0 = K.fk(self.model, q0) @ self.T_flange_tcp
        for f in np.linspace(0, 1, 21)[1:-1]:
            self._check_pose_soft(K.fk(self.model, q0 + f * (q - q0)) @ self.T_flange_tcp, T0)
        return q

    def move_l(self, T_base_tool, *, speed: float = 0.25, accel: float = 1.2, wait: bool = True) -> None:
        """Linear tool move to T_base_tool (4x4, m); speed m/s, accel m/s^2. Refused (MotionRefused,
        nothing sent) outside the workspace/cone, out of reach, or over the configured caps."""
        lim = self.cfg.limits
        self._check_speed(speed, accel, lim.max_speed_l, lim.max_accel_l, "m/s")
        try:
            T = np.asarray(T_base_tool, dtype=float)
        except (TypeError, ValueError):
            raise MotionRefused(f"{self.name}: target is not a 4x4 numeric transform") from None
        q_goal = self.plan_l(T)
        pose = T_to_ur_pose(T)
        self._move(lambda c: c.moveL(pose, speed, accel, True), "l", T, q_goal, wait,
                   est=self._duration(float(np.linalg.norm(T[:3, 3] - self.tcp_pose()[:3, 3])), speed, accel))

    def move_j(self, q, *, speed: float = 1.0, accel: float = 1.4, wait: bool = True) -> None:
        """Joint move to q (6, rad); speed rad/s, accel rad/s^2 of the leading joint."""
        lim = self.cfg.limits
        self._check_speed(speed, accel, lim.max_speed_j, lim.max_accel_j, "rad/s")
        q = self.plan_j(q)
        T = K.fk(self.model, q) @ self.T_flange_tcp
        qs = [float(v) for v in q]
        self._move(lambda c: c.moveJ(qs, speed, accel, True), "j", T, q, wait,
                   est=self._duration(float(np.max(np.abs(q - self.joints()))), min(speed, 2.0), accel))

    @staticmethod
    def _duration(dist: float, v: float, a: float) -> float:
        return dist / v + v / a if dist > v * v / a else 2 * math.sqrt(max(dist, 0.0) / a)

    def _move(self, send, kind: str, T_goal, q_goal, wait: bool, est: float) -> None:
        blocker = self.motion_blocker()
        if blocker is not None:
            st = self.safety()
            exc = DeviceFault if st in (SafetyState.PROTECTIVE_STOP, SafetyState.ESTOP, SafetyState.FAULT) else MotionRefused
            raise exc(f"{self.name}: motion not allowed: {blocker}")
        gen = self._stop_gen
        with self._lock:
            self._pending_moves += 1
            self._move_done.clear()
            self._move_error = None
        job = self._submit(lambda: self._run_move(send, kind, T_goal, q_goal, est, gen))
        if not wait:
            threading.Thread(target=self._reap, args=(job,), daemon=True).start()
            return
        job.done.wait()
        self._reap(job)
        if job.error is not None:
            raise job.error

    def _reap(self, job: _Job) -> None:
        job.done.wait()
        with self._lock:
            self._pending_moves -= 1
            if job.error is not None:
                self._move_error = job.error
                log.warning("%s: move failed: %s", self.name, job.error)
            if self._pending_moves == 0:
                self._move_done.set()

    def wait(self, timeout: float | None = None) -> None:
        """Wait for moves started with wait=False; raises the error of a failed one."""
        if not self._move_done.wait(timeout):
            raise DeviceUnavailable(f"{self.name}: move still running after {timeout} s")
        err, self._move_error = self._move_error, None
        if err is not None:
            raise err

    def _fail_if_blocked(self) -> None:
        if not self._link_ok:
            raise DeviceUnavailable(f"{self.name}: connection to {self.cfg.host} lost during the move")
        blocker = self.motion_blocker()
        if blocker is not None:
            raise DeviceFault(f"{self.name}: move aborted: {blocker}")
        if int(self._rcv.getRuntimeState()) != RUNTIME_PLAYING:
            raise DeviceFault(f"{self.name}: move aborted: control program stopped")

    def _run_move(self, send, kind, T_goal, q_goal, est: float, gen: int) -> None:
        """(control thread) Send an asynchronous move and watch it at the RTDE period."""
        if gen != self._stop_gen:
            raise MotionStopped(f"{self.name}: move cancelled by stop()")
        self._ensure_program()
        self._fail_if_blocked()
        self._moving.set()
        try:
            for attempt in range(4):
                if send(self._ctrl):
                    break
                self._fail_if_blocked()
                if attempt == 3:
                    raise DeviceFault(f"{self.name}: controller rejected the move")
                # after a link loss ur-rtde re-uploads its script in the background: wait and retry
                time.sleep(0.5)
                self._ensure_program()
            t0 = time.monotonic()
            deadline = t0 + 3.0 * est + 5.0
            every = max(1, round(0.008 / self._period))     # ask the worker for progress at most every 8 ms
            n = 0
            while True:
                if self._stop_evt.is_set() or gen != self._stop_gen:
                    self._send_stop(kind)
                    self._wait_still(2.0)
                    raise MotionStopped(f"{self.name}: move stopped by stop()")
                self._fail_if_blocked()     # safety and link on the receive interface, every RTDE period
                n += 1
                if n % every == 0 and self._ctrl.getAsyncOperationProgress() < 0:
                    break
                if time.monotonic() > deadline:
                    self._send_stop(kind)
                    raise DeviceFault(f"{self.name}: move did not finish within {deadline - t0:.1f} s")
                time.sleep(self._period)
            self._fail_if_blocked()
            self._check_arrival(kind, T_goal, q_goal)
        finally:
            self._moving.clear()

    def _check_arrival(self, kind, T_goal, q_goal) -> None:
        t_end = time.monotonic() + 0.5
        while True:
            self._fail_if_blocked()     # the receive stream may show a stop a period after the control one
            T = self.tcp_pose()
            err_p = float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3]))
            err_r = rotation_angle(T[:3, :3], T_goal[:3, :3])
            # at rest too: the controller's done flag can precede the last samples of the
            # deceleration on the receive stream, so a pose read then is still short of the goal
            qd = float(np.max(np.abs(self._rcv.getActualQd())))
            if err_p < 1e-3 and err_r < 2e-3 and qd < 1e-3:
                return
            if time.monotonic() > t_end:
                raise DeviceFault(f"{self.name}: move ended {err_p * 1000:.1f} mm / {math.degrees(err_r):.2f} deg "
                                  f"from its target (joint speed {qd:.4f} rad/s)")
            time.sleep(self._period)

    def _send_stop(self, kind: str) -> None:
        if self._ctrl is None:
            return
        lim = self.cfg.limits
        try:
            if kind == "l":
                self._ctrl.stopL(min(10.0, 2 * lim.max_accel_l), True)
            else:
                self._ctrl.stopJ(min(20.0, 2 * lim.max_accel_j), True)
        except Exception as e:  # a stop that cannot be sent leaves the protective layers
            log.warning("%s: stop command failed: %s", self.name, e)

    def _wait_still(self, timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if float(np.max(np.abs(self._rcv.getActualQd()))) < 1e-3:
                return
            time.sleep(self._period)

    def stop(self) -> None:
        """Stop motion: cancels queued moves and decelerates the running one. Any thread; never blocks."""
        self._stop_gen += 1
        self._stop_evt.set()
        if self._ctrl_thread is not None and self._ctrl_thread.is_alive():
            job = _Job(0, self._next_seq(), self._idle_stop)
            self._jobs.put(job)

    def _idle_stop(self) -> None:
        self._stop_evt.clear()
        if self._ctrl is not None and self._rcv is not None and self._link_ok:
            try:
                if float(np.max(np.abs(self._rcv.getActualQd()))) > 1e-3 and self._ctrl.isProgramRunning():
                    self._send_stop("j")
            except Exception:
                pass

    # ------------------------------------------------------------ I/O
    def set_tool_digital_out(self, n: int, value: bool) -> None:
        """Set tool digital output n (0 or 1)."""
        if n not in (0, 1):
            raise ValueError(f"tool digital output must be 0 or 1, got {n!r}")

        def do():
            if self._worker is None or not self._worker.alive():
                self._connect_control()
            if not self._io.setToolDigitalOut(n, bool(value)):
                raise DeviceUnavailable(f"{self.name}: controller did not accept tool output {n}")
        self._call(do, timeout=10.0)

    def tool_digital_in(self, n: int) -> bool:
        """Tool digital input n (0 or 1)."""
        if n not in (0, 1):
            raise ValueError(f"tool digital input must be 0 or 1, got {n!r}")
        return bool(int(self._receive().getActualDigitalInputBits()) >> (16 + n) & 1)

    def tool_digital_out(self, n: int) -> bool:
        """Read back tool digital output n."""
        return bool(int(self._receive().getActualDigitalOutputBits()) >> (16 + n) & 1)

    def set_standard_digital_out(self, n: int, value: bool) -> None:
        """Set standard digital output n (0..7)."""
        if not 0 <= n <= 7:
            raise ValueError(f"standard digital output must be 0..7, got {n!r}")
        self._call(lambda: self._io.setStandardDigitalOut(n, bool(value)), timeout=10.0)

    # ------------------------------------------------------------ protective stop handling
    def unlock_protective_stop(self) -> None:
        """Operator-requested unlock: refused in an e-stop and before 5 s; re-uploads the script."""
        st = self.safety()
        if st == SafetyState.ESTOP:
            raise DeviceFault(f"{self.name}: e-stops are never cleared remotely")
        if st != SafetyState.PROTECTIVE_STOP:
            return
        self._unlock()

    def _unlock(self) -> None:
        since = self._protective_seen or time.monotonic()
        wait = self.cfg.unlock_delay - (time.monotonic() - since)
        if wait > 0:
            raise DeviceFault(f"{self.name}: protective stop can be unlocked in {wait:.1f} s, not before")
        self._dash.call("close safety popup")
        reply = self._dash.call("unlock protective stop")
        if not reply.startswith("Protective stop releasing"):
            raise DeviceFault(f"{self.name}: unlock refused: {reply}")
        t_end = time.monotonic() + 3.0
        while self.safety() == SafetyState.PROTECTIVE_STOP and time.monotonic() < t_end:
            time.sleep(0.02)
        self._protective_seen = None
        if self._ctrl_thread is not None and self._ctrl_thread.is_alive():
            self._call(self._ensure_program, timeout=15.0)

    # ------------------------------------------------------------ monitor: link watchdog, auto unlock
    def _stale_after(self) -> float:
        return max(0.5, 50 * self._period)

    def _monitor_loop(self) -> None:
        while self._running.is_set() and not self._shutdown_done:
            time.sleep(0.02)
            try:
                self._watch_link()
                if self._link_ok:
                    self._watch_safety()
            except Exception as e:  # the monitor must keep running
                log.warning("%s: monitor: %s", self.name, e)

    def _watch_link(self) -> None:
        r = self._rcv
        alive = False
        if r is not None:
            try:
                ts = r.getTimestamp()
                now = time.monotonic()
                last_ts, last_t = self._last_ts
                if ts != last_ts:
                    self._last_ts = (ts, now)
                    alive = r.isConnected()
                else:
                    alive = r.isConnected() and now - last_t < self._stale_after()
            except Exception:
                alive = False
        if alive:
            return
        if self._link_ok:
            log.warning("%s: link to %s lost; reconnecting", self.name, self.cfg.host)
        self._link_ok = False
        w = self._worker
        if w is not None:
            w.kill()        # its ur-rtde would reconnect on its own; a fresh worker is started instead
        self._reconnect()

    def _reconnect(self) -> None:
        """Rebuild the receive interface with backoff. An interface whose C++ reader may still be
        blocked on a stalled socket is never disconnected (that call would block with the GIL held);
        it is kept aside instead. The control interface reconnects by itself (ur-rtde does that in
        its own reader thread) and is checked before the next command."""
        initial, factor, cap = self.cfg.reconnect_backoff
        delay = initial
        while self._running.is_set() and not self._shutdown_done:
            if self._rcv is not None and self._rcv_advancing(0.2):
                self._link_ok = True
                log.info("%s: link to %s resumed", self.name, self.cfg.host)
                return
            try:
                new = self._make_receive()
                old, self._rcv = self._rcv, new
                if old is not None:
                    # disconnect() of a receive interface whose reader ended segfaults in ur-rtde 1.6.5,
                    # and blocks on a stalled one: keep it aside
                    _keep_forever(old)
                self._last_ts = (self._rcv.getTimestamp(), time.monotonic())
                self._link_ok = True
                self._reconnects += 1
                log.info("%s: reconnected to %s", self.name, self.cfg.host)
                return
            except DeviceError as e:
                log.info("%s: reconnect failed (%s); next try in %.1f s", self.name, e, delay)
            t_end = time.monotonic() + delay
            while time.monotonic() < t_end and self._running.is_set():
                time.sleep(0.05)
            delay = min(cap, delay * factor)

    def _rcv_advancing(self, window: float) -> bool:
        try:
            ts0 = self._rcv.getTimestamp()
            t_end = time.monotonic() + window
            while time.monotonic() < t_end:
                time.sleep(0.02)
                if self._rcv.getTimestamp() != ts0:
                    self._last_ts = (self._rcv.getTimestamp(), time.monotonic())
                    return True
        except Exception:
            pass
        return False

    def _watch_safety(self) -> None:
        st = self.safety()
        if st != SafetyState.PROTECTIVE_STOP:
            if st.motion_allowed:
                self._protective_seen = None
            return
        now = time.monotonic()
        if self._protective_seen is None:
            self._protective_seen = now
            log.warning("%s: protective stop", self.name)
        if not self.cfg.auto_unlock_protective_stop or self._auto_unlocks >= self.cfg.max_auto_unlocks:
            return
        if now - self._protective_seen < self.cfg.unlock_delay:
            return
        self._auto_unlocks += 1
        log.warning("%s: automatic protective-stop unlock %d/%d", self.name, self._auto_unlocks,
                    self.cfg.max_auto_unlocks)
        try:
            self._unlock()
        except DeviceError as e:
            log.warning("%s: automatic unlock failed: %s", self.name, e)
