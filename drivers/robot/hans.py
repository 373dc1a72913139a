"""Han's Robot (Elfin, S30) driver over the vendor ASCII command protocol on TCP 10003.

Wire format: request ``Cmd,<rbtID>,<params>,;``, reply ``Cmd,OK,<values>,;`` or
``Cmd,Fail,<code>,;``; an unknown command gets ``errorcmd``. Poses on the wire are
[X, Y, Z, RX, RY, RZ] in mm and degrees (converted at this boundary with
cellctl.geometry.hans_pose_to_T / T_to_hans_pose); joints in degrees; speeds mm/s or deg/s.

One S30 box drives one or two arms: make one HansRobot per arm with ``robot_id`` 0 or 1 (the
box-level bring-up commands are idempotent, so both arms may run it).
"""
from __future__ import annotations

import logging
import math
import socket
import threading
import time

import numpy as np

from cellctl.config import HansConfig, WorkspaceConfig
from cellctl.errors import DeviceError, DeviceFault, DeviceUnavailable, MotionRefused
from cellctl.geometry import T_to_hans_pose, hans_pose_to_T
from cellctl.safety import check_target
from cellctl.drivers.base import SafetyState, ShutdownStopsMotion
from cellctl.drivers.robot._common import (check_joint_path, check_linear_path, check_positive, joint_target,
                                           near_pose, pose_target)

log = logging.getLogger(__name__)

# ReadCurFSM states (HRIF numbering)
FSM_EMERGENCY_STOP = 5
FSM_SAFETY_GUARD = 12
FSM_COLLISION_STOP = 21
FSM_ERROR = 22
FSM_DISABLE = 24
FSM_MOVING = 25
FSM_HOLDING = 32
FSM_STANDBY = 33
FSM_NAMES = {0: "UnInitialize", 5: "EmergencyStop", 12: "SafetyGuard", 21: "CollisionStop", 22: "Error",
             24: "Disable", 25: "Moving", 32: "Holding", 33: "StandBy"}

# Fail codes used by this driver and the project's fake controller. 20018 ("already
# electrified") is the controller's documented code; the others are this project's table
# (a site with other firmware extends it here).
ERR_BOX_NOT_CONNECTED = 20001
ERR_MASTER_NOT_STARTED = 20010
ERR_ALREADY_ELECTRIFIED = 20018
ERR_ALREADY_STARTED = 20019
ERR_NOT_ELECTRIFIED = 20020
ERR_NOT_ENABLED = 39001
ERR_IN_ERROR = 39002
ERR_EMERGENCY_STOP = 39003
ERR_SAFETY_GUARD = 39004
ERR_BUSY = 39005
ERR_UNREACHABLE = 39006
ERR_BAD_PARAMETERS = 39007
ERR_UNKNOWN_FRAME = 39008
ERR_JOINT_LIMIT = 39009
ERR_BAD_ROBOT_ID = 39010
ERRORS = {
    ERR_BOX_NOT_CONNECTED: "control box not connected (ConnectToBox first)",
    ERR_MASTER_NOT_STARTED: "master not started (StartMaster first)",
    ERR_ALREADY_ELECTRIFIED: "already electrified",
    ERR_ALREADY_STARTED: "master already started",
    ERR_NOT_ELECTRIFIED: "arm not electrified (Electrify first)",
    ERR_NOT_ENABLED: "arm not enabled (GrpPowerOn first)",
    ERR_IN_ERROR: "arm in error state (GrpReset needed)",
    ERR_EMERGENCY_STOP: "emergency stop active",
    ERR_SAFETY_GUARD: "safety guard active",
    ERR_BUSY: "arm busy (moving)",
    ERR_UNREACHABLE: "target not reachable (no inverse kinematics solution)",
    ERR_BAD_PARAMETERS: "bad parameters",
    ERR_UNKNOWN_FRAME: "unknown TCP or UCS name",
    ERR_JOINT_LIMIT: "joint target outside joint limits",
    ERR_BAD_ROBOT_ID: "no arm with this robot id",
}
# codes that mean "try again later" (DeviceUnavailable); the rest are faults or refusals
RETRYABLE = {ERR_BOX_NOT_CONNECTED, ERR_MASTER_NOT_STARTED, ERR_NOT_ELECTRIFIED, ERR_BUSY}
REFUSALS = {ERR_UNREACHABLE, ERR_BAD_PARAMETERS, ERR_JOINT_LIMIT}
# bring-up codes that mean "already done"
ALREADY = {ERR_ALREADY_ELECTRIFIED, ERR_ALREADY_STARTED}


def describe_error(code: int) -> str:
    return ERRORS.get(code, "controller error")


class HansCommandFailed(DeviceFault):
    """The controller answered ``Fail`` with ``code`` to ``command`` (unrecoverable class)."""

    def __init__(self, command: str, code: int, extra: str = ""):
        self.command, self.code = command, code
        super().__init__(f"{command} failed with code {code}: {describe_error(code)}{extra}")


class HansUnavailable(DeviceUnavailable):
    """The controller is not reachable, or answered with a retryable ``code`` (None if no reply)."""

    def __init__(self, msg: str, code: int | None = None):
        self.code = code
        super().__init__(msg)


class HansMotionFailed(DeviceFault):
    """A motion ended without reaching its target (stop, e-stop, guard, error); ``fsm`` is the
    controller state, ``code`` its error code (0 if none)."""

    def __init__(self, msg: str, fsm: int | None = None, code: int = 0):
        self.fsm, self.code = fsm, code
        super().__init__(msg)


def _fmt(v: float) -> str:
    return f"{v:.6f}".rstrip("0").rstrip(".") if v != 0 else "0"


class _Channel:
    """One TCP connection to the controller: send ``Cmd,...,;`` and read one ``...;`` reply."""

    def __init__(self, host: str, port: int, connect_timeout: float, reply_timeout: float):
        self.lock = threading.Lock()
        self._buf = b""
        self.broken = False
        self.reply_timeout = reply_timeout
        try:
            self.sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as e:
            raise HansUnavailable(f"cannot connect to Han's controller {host}:{port}: {e}") from None
        self.sock.settimeout(reply_timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def call(self, line: str) -> list[str]:
        """Send one request; return the reply split on commas (trailing empty field dropped).
        The whole reply must arrive within the reply timeout (s), however it trickles in.
        After a timeout or error the channel is closed for good (a late reply must never be
        taken for the answer to a later request)."""
        with self.lock:
            if self.broken:
                raise HansUnavailable("connection to Han's controller already closed")
            try:
                self.sock.settimeout(self.reply_timeout)
                self.sock.sendall(line.encode("ascii"))
                deadline = time.monotonic() + self.reply_timeout
                while b";" not in self._buf:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise socket.timeout
                    self.sock.settimeout(left)
                    chunk = self.sock.recv(4096)
                    if not chunk:
                        self.close()
                        raise HansUnavailable("Han's controller closed the connection")
                    self._buf += chunk
            except socket.timeout:
                self.close()
                raise HansUnavailable(f"no reply from Han's controller to {line.split(',')[0]} "
                                      f"within {self.reply_timeout:.1f} s") from None
            except OSError as e:
                self.close()
                raise HansUnavailable(f"connection to Han's controller lost: {e}") from None
            reply, _, self._buf = self._buf.partition(b";")
        text = reply.decode("ascii", "replace").strip()
        parts = [p.strip() for p in text.split(",")]
        if parts and parts[-1] == "":
            parts.pop()
        return parts

    def close(self):
        self.broken = True
        try:
            self.sock.close()
        except OSError:
            pass


class HansRobot(ShutdownStopsMotion):
    """One Han's arm (``cfg.robot_id`` 0 or 1 on an S30 box) implementing the Robot protocol.

    Units: T_base_tool in metres, joints in radians, speed m/s (linear) or rad/s (joint),
    accel m/s^2 or rad/s^2. Every motion target is checked against ``workspace`` (a
    WorkspaceConfig; the default box when None) and the speed caps in ``cfg.limits`` before
    anything is sent; a refused target raises MotionRefused and the arm stays usable.
    """

    def __init__(self, name: str, cfg: HansConfig, workspace: WorkspaceConfig | None = None):
        self.name = name
        self.cfg = cfg
        self.workspace = workspace if workspace is not None else WorkspaceConfig()
        self._cmd: _Channel | None = None
        self._stop_ch: _Channel | None = None
        self._stop_event = threading.Event()
        self._cmd_seq = 0
        self._last_state: dict = {}
        self._shut = False

    # ------------------------------------------------------------ wire
    def _channel(self) -> _Channel:
        if self._cmd is None:
            raise DeviceUnavailable(f"{self.name}: not connected (configure() first)")
        return self._cmd

    def _request(self, cmd: str, *params, rbt: bool = True, ch: _Channel | None = None,
                 allow: set[int] = frozenset()) -> list[str]:
        fields = [cmd] + ([str(self.cfg.robot_id)] if rbt else []) + [
            _fmt(p) if isinstance(p, float) else str(p) for p in params]
        line = ",".join(fields) + ",;"
        ch = ch or self._channel()
        try:
            parts = ch.call(line)
        except HansUnavailable:
            if ch is self._cmd:
                self._drop()
            raise
        if not parts or parts[0] == "errorcmd":
            raise DeviceFault(f"{self.name}: controller does not know command {cmd!r} (errorcmd)")
        if parts[0] != cmd or len(parts) < 2:
            raise DeviceFault(f"{self.name}: unexpected reply to {cmd}: {','.join(parts)!r}")
        if parts[1] == "OK":
            return parts[2:]
        if parts[1] == "Fail":
            try:
                code = int(parts[2])
            except (IndexError, ValueError):
                raise DeviceFault(f"{self.name}: {cmd} failed without a readable code: {','.join(parts)!r}") from None
            if code in allow:
                return []
            if code in RETRYABLE:
                raise HansUnavailable(f"{self.name}: {cmd} failed with code {code}: {describe_error(code)}", code)
            if code in REFUSALS:
                err = MotionRefused(f"{self.name}: controller refused {cmd} with code {code}: {describe_error(code)}")
                err.code = code
                raise err
            raise HansCommandFailed(cmd, code)
        raise DeviceFault(f"{self.name}: unexpected reply to {cmd}: {','.join(parts)!r}")

    def _drop(self):
        for ch in (self._cmd, self._stop_ch):
            if ch is not None:
                ch.close()
        self._cmd = self._stop_ch = None

    # ------------------------------------------------------------ lifecycle
    def configure(self) -> None:
        """Open the command and stop connections and read the arm's state (identity check)."""
        if self._cmd is not None:
            return
        c = self.cfg
        self._cmd = _Channel(c.host, c.port, c.connect_timeout, c.reply_timeout)
        try:
            self._stop_ch = _Channel(c.host, c.port, c.connect_timeout, c.reply_timeout)
            self.read_state()
        except DeviceError:
            self._drop()
            raise
        log.info("%s: connected to Han's controller %s:%d arm %d (%s)", self.name, c.host, c.port,
                 c.robot_id, FSM_NAMES.get(self._last_state.get("fsm"), "?"))

    def activate(self) -> None:
        """Bring the arm up: ConnectToBox, Electrify, StartMaster, GrpReset, GrpPowerOn, then wait
        for StandBy. Refuses (DeviceFault) while an e-stop or safety guard is active: those are
        never cleared remotely."""
        self.configure()
        st = self.read_state()
        if st["estop"] or st["fsm"] == FSM_EMERGENCY_STOP:
            raise DeviceFault(f"{self.name}: emergency stop active; release it at the cell, then activate again")
        if st["safety_guard"] or st["fsm"] == FSM_SAFETY_GUARD:
            raise DeviceFault(f"{self.name}: safety guard active; clear it at the cell, then activate again")
        if st["fsm"] == FSM_STANDBY:
            return
        self._request("ConnectToBox", rbt=False)
        for cmd in ("Electrify", "StartMaster"):
            try:
                self._request(cmd, rbt=False, allow=ALREADY)
            except (HansCommandFailed, HansUnavailable) as e:
                # firmware differ in their "already done" codes: go on when the box is powered
                if getattr(e, "code", None) is None or not self.read_state()["powered"]:
                    raise
                log.info("%s: %s answered code %s with the box powered; continuing", self.name, cmd, e.code)
        self._request("GrpReset")
        self._request("GrpPowerOn")
        deadline = time.monotonic() + self.cfg.enable_timeout
        while True:
            fsm = self.read_fsm()
            if fsm == FSM_STANDBY:
                return
            if fsm in (FSM_EMERGENCY_STOP, FSM_SAFETY_GUARD, FSM_ERROR):
                raise DeviceFault(f"{self.name}: bring-up ended in {FSM_NAMES[fsm]}")
            if time.monotonic() > deadline:
                raise DeviceUnavailable(f"{self.name}: arm not in StandBy {self.cfg.enable_timeout:.1f} s "
                                        f"after GrpPowerOn (state {FSM_NAMES.get(fsm, fsm)})")
            time.sleep(self.cfg.poll_period)

    def deactivate(self) -> None:
        """Stop motion and disable the servos (GrpPowerOff)."""
        if self._cmd is None:
            return
        self.stop()
        self._request("GrpPowerOff")

    def cleanup(self) -> None:
        self._drop()

    def _connected(self) -> bool:
        return self._cmd is not None

    def status(self) -> dict:
        st = dict(self._last_state)
        return {"name": self.name, "type": "hans", "host": self.cfg.host, "robot_id": self.cfg.robot_id,
                "connected": self._cmd is not None,
                "fsm": FSM_NAMES.get(st.get("fsm"), st.get("fsm")),
                "error_code": st.get("error_code", 0), "moving": bool(st.get("moving", False))}

    # ------------------------------------------------------------ state
    def read_fsm(self) -> int:
        """ReadCurFSM: the controller state number (FSM_* constants)."""
        vals = self._request("ReadCurFSM")
        try:
            fsm = int(vals[0])
        except (IndexError, ValueError):
            raise DeviceFault(f"{self.name}: bad ReadCurFSM reply {vals!r}") from None
        self._last_state["fsm"] = fsm
        return fsm

    def read_state(self) -> dict:
        """ReadRobotState + ReadCurFSM as a dict of plain values."""
        vals = self._request("ReadRobotState")
        if len(vals) < 13:
            raise DeviceFault(f"{self.name}: ReadRobotState returned {len(vals)} values, expected 13")
        try:
            f = [int(float(v)) for v in vals[:13]]
        except ValueError:
            raise DeviceFault(f"{self.name}: bad ReadRobotState reply {vals!r}") from None
        st = {"moving": bool(f[0]), "enabled": bool(f[1]), "error": bool(f[2]), "error_code": f[3],
              "error_axis": f[4], "brake_open": bool(f[5]), "paused": bool(f[6]), "estop": bool(f[7]),
              "safety_guard": bool(f[8]), "powered": bool(f[9]), "box_connected": bool(f[10]),
              "blending_done": bool(f[11]), "in_position": bool(f[12])}
        st["fsm"] = self.read_fsm()
        self._last_state = st
        return st

    def _act_pos(self) -> tuple[list[float], list[float]]:
        vals = self._request("ReadActPos")
        if len(vals) < 12:
            raise DeviceFault(f"{self.name}: ReadActPos returned {len(vals)} values, expected 24")
        try:
            v = [float(x) for x in vals[:12]]
        except ValueError:
            raise DeviceFault(f"{self.name}: bad ReadActPos reply {vals!r}") from None
        return v[:6], v[6:12]

    def tcp_pose(self) -> np.ndarray:
        """T_base_tool (4x4, metres) of the configured TCP in the configured UCS."""
        return hans_pose_to_T(self._act_pos()[1])

    def joints(self) -> np.ndarray:
        """Joint positions, radians."""
        return np.radians(self._act_pos()[0])

    def forward_kinematics(self, q) -> np.ndarray:
        """T_base_tool (metres) the controller computes for joints q (radians), via ACS2PCS."""
        q_deg = np.degrees(np.asarray(q, dtype=float))
        vals = self._request("ACS2PCS", *map(float, q_deg), *([0.0] * 6), *([0.0] * 6))
        try:
            return hans_pose_to_T([float(v) for v in vals[:6]])
        except (ValueError, IndexError):
            raise DeviceFault(f"{self.name}: bad ACS2PCS reply {vals!r}") from None

    def safety(self) -> SafetyState:
        """Safety state from ReadRobotState / ReadCurFSM."""
        st = self.read_state()
        if st["estop"] or st["fsm"] == FSM_EMERGENCY_STOP:
            return SafetyState.ESTOP
        if st["safety_guard"] or st["fsm"] == FSM_SAFETY_GUARD:
            return SafetyState.SAFEGUARD_STOP
        if st["fsm"] == FSM_COLLISION_STOP:
            return SafetyState.PROTECTIVE_STOP
        if st["error"] or st["fsm"] == FSM_ERROR:
            return SafetyState.FAULT
        return SafetyState.NORMAL

    def is_moving(self) -> bool:
        return self.read_fsm() == FSM_MOVING

    # ------------------------------------------------------------ motion
    def _check_speed(self, speed: float, accel: float, vmax: float, amax: float, unit: str):
        check_positive(self.name, "speed", speed, vmax, unit)
        check_positive(self.name, "accel", accel, amax, unit + "/s")

    def _ready_for_motion(self) -> dict:
        st = self.read_state()
        fsm = st["fsm"]
        if fsm == FSM_EMERGENCY_STOP or st["estop"]:
            raise DeviceFault(f"{self.name}: emergency stop active, motion refused")
        if fsm == FSM_SAFETY_GUARD or st["safety_guard"]:
            raise DeviceFault(f"{self.name}: safety guard active, motion refused")
        if fsm == FSM_COLLISION_STOP:
            raise HansMotionFailed(f"{self.name}: arm in CollisionStop, motion refused; reset() after checking the cell",
                                   fsm, st["error_code"])
        if fsm == FSM_ERROR or st["error"]:
            raise HansMotionFailed(f"{self.name}: arm in error {st['error_code']} "
                                   f"({describe_error(st['error_code'])}), motion refused", fsm, st["error_code"])
        if fsm == FSM_MOVING:
            raise DeviceUnavailable(f"{self.name}: arm is already moving")
        if fsm != FSM_STANDBY:
            raise DeviceUnavailable(f"{self.name}: arm not ready for motion (state {FSM_NAMES.get(fsm, fsm)}); "
                                    "activate() first")
        return st

    def move_l(self, T_base_tool, *, speed: float = 0.25, accel: float = 1.2, wait: bool = True) -> None:
        """Linear tool move to T_base_tool (4x4, metres); speed m/s, accel m/s^2. The target, and
        the way there (when the arm starts inside), must lie in the workspace."""
        T = pose_target(self.name, T_base_tool, self.workspace)
        lim = self.cfg.limits
        self._check_speed(speed, accel, lim.max_speed_l, lim.max_accel_l, "m/s")
        pose = T_to_hans_pose(T)
        self._ready_for_motion()
        q_ref, pose_now = self._act_pos()
        check_linear_path(self.name, hans_pose_to_T(pose_now), T, self.workspace)
        self._waypoint(pose, q_ref, speed * 1000.0, accel * 1000.0, move_type=1, use_joint=0)
        if wait:
            self._wait_motion(target_pose=pose)

    def move_j(self, q, *, speed: float = 1.0, accel: float = 1.4, wait: bool = True) -> None:
        """Joint move to q (6 joints, radians); speed rad/s, accel rad/s^2. The tool pose at q
        (from the controller's forward kinematics) must lie in the workspace, and so must the
        poses along the joint-interpolated way there (when the arm starts inside)."""
        q = joint_target(self.name, q)
        lim = self.cfg.limits
        self._check_speed(speed, accel, lim.max_speed_j, lim.max_accel_j, "rad/s")
        check_target(self.forward_kinematics(q), self.workspace)
        self._ready_for_motion()
        q_now, pose_now = self._act_pos()
        check_joint_path(self.name, self.forward_kinematics, np.radians(q_now), q, self.workspace)
        q_deg = [float(v) for v in np.degrees(q)]
        self._waypoint(pose_now, q_deg, math.degrees(speed), math.degrees(accel), move_type=0, use_joint=1)
        if wait:
            self._wait_motion(target_joints=q_deg)

    def _waypoint(self, pose, q_deg, vel, acc, *, move_type: int, use_joint: int):
        self._cmd_seq += 1
        self._stop_event.clear()
        self._request("WayPoint", *map(float, pose), *map(float, q_deg), self.cfg.tcp_name, self.cfg.ucs_name,
                      float(vel), float(acc), float(self.cfg.blend_radius_mm), move_type, use_joint, 0, 0, 0,
                      f"cellctl{self._cmd_seq}")

    def _wait_motion(self, target_pose=None, target_joints=None):
        """Poll until the move ends; raise HansMotionFailed if it ended anywhere but at the target."""
        t0 = time.monotonic()
        deadline = t0 + self.cfg.move_timeout
        started = False
        while True:
            st = self.read_state()
            fsm = st["fsm"]
            if fsm == FSM_MOVING or st["moving"]:
                started = True
            elif fsm == FSM_STANDBY and not st["moving"]:
                if self._stop_event.is_set():
                    raise HansMotionFailed(f"{self.name}: motion stopped before reaching its target", fsm)
                if self._at_target(target_pose, target_joints):
                    return
                if started or time.monotonic() - t0 > 0.5:
                    raise HansMotionFailed(f"{self.name}: motion ended away from its target", fsm)
            elif fsm == FSM_HOLDING:
                pass   # paused (GrpInterrupt): wait for GrpContinue or a stop
            else:
                code = st["error_code"]
                what = FSM_NAMES.get(fsm, str(fsm))
                raise HansMotionFailed(f"{self.name}: motion aborted, arm in {what}"
                                       + (f" (error {code}: {describe_error(code)})" if code else ""), fsm, code)
            if time.monotonic() > deadline:
                self.stop()
                raise HansMotionFailed(f"{self.name}: motion not finished within {self.cfg.move_timeout:.0f} s; stopped")
            time.sleep(self.cfg.poll_period)

    def _at_target(self, target_pose, target_joints) -> bool:
        q, pose = self._act_pos()
        if target_joints is not None:
            return bool(np.max(np.abs(np.subtract(q, target_joints))) < 0.05)
        if target_pose is not None:
            return near_pose(hans_pose_to_T(pose), hans_pose_to_T(target_pose))
        return True

    def stop(self) -> None:
        """GrpStop on the separate stop connection; safe from any thread, returns within the
        reply timeout even while another thread waits on a move."""
        self._stop_event.set()
        ch = self._side_channel() or self._cmd
        if ch is None:
            return
        try:
            self._request("GrpStop", ch=ch)
        except DeviceError as e:
            log.warning("%s: GrpStop failed: %s", self.name, e)

    def _side_channel(self) -> _Channel | None:
        return self._stop_ch if self._stop_ch is not None and not self._stop_ch.broken else None

    def pause(self) -> None:
        """GrpInterrupt: hold the current motion (resume with resume())."""
        self._request("GrpInterrupt", ch=self._side_channel())

    def resume(self) -> None:
        """GrpContinue: resume a held motion."""
        self._request("GrpContinue", ch=self._side_channel())

    def reset(self) -> None:
        """GrpReset then GrpPowerOn after an error (not an e-stop, which is cleared at the cell)."""
        self._request("GrpReset")
        self._request("GrpPowerOn")
