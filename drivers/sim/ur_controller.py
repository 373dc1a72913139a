"""Fake UR controller (own process): RTDE 30004, dashboard 29999, script 30003, a simulated UR10/UR10e
arm acting on the simulated world, and a JSON-lines control socket for fault injection.

It speaks what the unmodified ur-rtde client needs (RTDEReceiveInterface, RTDEControlInterface,
RTDEIOInterface): RTDE protocol v2 framing, output/input recipes, streaming at 125 Hz (CB3, ur10) or
500 Hz (e-Series, ur10e), and an emulation of the uploaded rtde_control script's register handshake
(command id in input_int_register_0, arguments in input_double_register_*, output_int_register_0
1 = ready / 2 = done). Motion follows trapezoidal velocity profiles within joint speed/acceleration
limits; actual_q and actual_TCP_pose come from the arm's DH kinematics.

Run: ``python -m cellctl.drivers.sim.ur_controller --host 127.0.0.10 --model ur10`` (or ``cellctl sim ur``).
It prints ``WORLD_PORT n``, ``CONTROL_PORT n`` and ``READY`` on stdout. Inject faults with
``cellctl sim ur --control HOST:PORT --inject protective_stop`` or :func:`inject`.
"""
from __future__ import annotations

import argparse
import json
import math
import socket
import struct
import sys
import threading
import time

import numpy as np

from cellctl.drivers.sim import ur_kinematics as K
from cellctl.drivers.sim.world import World, WorldServer
from cellctl.geometry import T_to_ur_pose, inv_T, make_T, rotation_angle, ur_pose_to_T
from cellctl.stopsignal import StopSignal

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

# RTDE package types
V_PROTO, V_CTRL, T_MSG, T_OUT, T_IN, T_START, T_PAUSE, T_DATA = 86, 118, 77, 79, 73, 83, 80, 85

# enumerations (UR RTDE guide)
ROBOT_POWER_OFF, ROBOT_POWER_ON, ROBOT_IDLE, ROBOT_RUNNING = 3, 4, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_SAFEGUARD, SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP = 1, 3, 5, 6, 7
RT_STOPPED, RT_PLAYING, RT_PAUSED = 1, 2, 4
ROBOT_MODE_NAMES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
                    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING"}
SAFETY_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                     6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}

# rtde_control script command ids (continuous commands never signal "done")
CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK = 1, 2, 3, 4
CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_SET_PAYLOAD = 15, 16, 17
CMD_SET_TCP, CMD_IK_ARGS, CMD_PROTECTIVE_STOP, CMD_STOPL, CMD_STOPJ = 29, 30, 31, 33, 34
CMD_GET_TCP_OFFSET, CMD_FK_DEFAULT, CMD_FK_ARGS, CMD_IK_DEFAULT, CMD_IS_STEADY = 40, 43, 44, 46, 47
CMD_IS_POSE_OK, CMD_IS_JOINTS_OK, CMD_STOP_SCRIPT = 36, 37, 255
CONTINUOUS_CMDS = {6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71, 99}

# ---------------------------------------------------------------- RTDE field table
_V6, _V3 = "6d", "3d"
OUTPUT_TYPES: dict[str, tuple[str, str]] = {}   # name -> (RTDE type name, struct code)


def _reg(names, tname, code):
    for n in names:
        OUTPUT_TYPES[n] = (tname, code)


_reg(["timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
      "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
      "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "io_current",
      "euromap67_24V_voltage", "euromap67_24V_current", "tool_analog_input0", "tool_analog_input1",
      "tool_output_current", "tool_temperature", "tcp_force_scalar", "payload", "joint_position_deviation_ratio",
      "collision_detection_ratio"], "DOUBLE", "d")
_reg(["target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
      "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force",
      "target_TCP_pose", "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "payload_inertia",
      "ft_raw_wrench", "actual_current_window", "actual_current_as_torque", "target_current_as_torque"],
     "VECTOR6D", _V6)
_reg(["actual_tool_accelerometer", "elbow_position", "elbow_velocity", "payload_cog"], "VECTOR3D", _V3)
_reg(["actual_digital_input_bits", "actual_digital_output_bits"], "UINT64", "Q")
_reg(["robot_mode", "safety_mode", "safety_status", "tool_output_voltage", "time_scale_source"], "INT32", "i")
_reg(["joint_mode"], "VECTOR6INT32", "6i")
_reg(["runtime_state", "robot_status_bits", "safety_status_bits", "analog_io_types", "euromap67_input_bits",
      "euromap67_output_bits", "tool_mode", "tool_analog_input_types", "output_bit_registers0_to_31",
      "output_bit_registers32_to_63", "input_bit_registers0_to_31", "input_bit_registers32_to_63",
      "script_control_line"], "UINT32", "I")
_reg(["tool_output_mode", "tool_digital_output0_mode", "tool_digital_output1_mode"], "UINT8", "B")
for _i in range(48):
    _reg([f"output_int_register_{_i}", f"input_int_register_{_i}"], "INT32", "i")
    _reg([f"output_double_register_{_i}", f"input_double_register_{_i}"], "DOUBLE", "d")
for _i in range(64, 128):
    _reg([f"output_bit_register_{_i}", f"input_bit_register_{_i}"], "BOOL", "?")

INPUT_TYPES: dict[str, tuple[str, str]] = {
    "speed_slider_mask": ("UINT32", "I"), "speed_slider_fraction": ("DOUBLE", "d"),
    "standard_digital_output_mask": ("UINT8", "B"), "standard_digital_output": ("UINT8", "B"),
    "configurable_digital_output_mask": ("UINT8", "B"), "configurable_digital_output": ("UINT8", "B"),
    "tool_digital_output_mask": ("UINT8", "B"), "tool_digital_output": ("UINT8", "B"),
    "standard_analog_output_mask": ("UINT8", "B"), "standard_analog_output_type": ("UINT8", "B"),
    "standard_analog_output_0": ("DOUBLE", "d"), "standard_analog_output_1": ("DOUBLE", "d"),
    "input_bit_registers0_to_31": ("UINT32", "I"), "input_bit_registers32_to_63": ("UINT32", "I"),
    "external_force_torque": ("VECTOR6D", _V6),
}
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = ("INT32", "i")
    INPUT_TYPES[f"input_double_register_{_i}"] = ("DOUBLE", "d")
for _i in range(64, 128):
    INPUT_TYPES[f"input_bit_register_{_i}"] = ("BOOL", "?")


def _log(msg: str) -> None:
    print(f"[ur-sim] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- motion
class Motion:
    """A point-to-point move along a path parameter s in [0, L] with an online trapezoidal profile.

    Joint moves: s in radians of the leading joint, all joints synchronised. Linear moves: s in metres
    of TCP travel (rotation-only moves use 0.2 m per radian)."""

    def __init__(self, kind: str, L: float, v: float, a: float):
        self.kind, self.L, self.v, self.a = kind, max(L, 0.0), max(v, 1e-6), max(a, 1e-6)
        self.s, self.sd = 0.0, 0.0
        self.stop_decel: float | None = None
        self.hold = False          # pause/safeguard: decelerate and wait
        self.done = self.L <= 1e-12
        self.is_async = False
        self.async_signalled = False

    def step(self, dt: float) -> None:
        if self.done:
            return
        if self.stop_decel is not None or self.hold:
            dec = self.stop_decel if self.stop_decel is not None else self.a * 4
            sd_new = max(0.0, self.sd - dec * dt)
            ds = 0.5 * (self.sd + sd_new) * dt
            self.s = min(self.L, self.s + ds)
            self.sd = sd_new
            if self.stop_decel is not None and sd_new <= 0.0:
                self.done = True
            return
        remaining = self.L - self.s
        sd_new = min(self.v, self.sd + self.a * dt, math.sqrt(2 * self.a * max(remaining, 0.0)))
        ds = 0.5 * (self.sd + sd_new) * dt
        if ds >= remaining - 1e-12 or (remaining < 1e-9):
            self.s, self.sd, self.done = self.L, 0.0, True
            return
        if sd_new <= 1e-9 and self.sd <= 1e-9:
            # the braking bound reached zero before the end (discretisation): creep to the end
            sd_new = min(self.v, self.a * dt)
            ds = sd_new * dt
        self.s += ds
        self.sd = sd_new

    @property
    def frac(self) -> float:
        return 1.0 if self.L <= 1e-12 else min(1.0, self.s / self.L)


# ---------------------------------------------------------------- the simulated controller
class URSim:
    """Arm, safety system, program runtime and I/O of one simulated UR controller."""

    def __init__(self, model: str = "ur10", world: World | None = None, q0=None):
        self.m = K.model(model)
        self.model_name = model
        self.e_series = model.endswith("e")
        self.freq = 500.0 if self.e_series else 125.0
        self.world = world
        self.lock = threading.RLock()
        self.tick_cond = threading.Condition(self.lock)
        self.t0 = time.monotonic()
        self.q = np.array(q0 if q0 is not None else [math.pi, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], dtype=float)
        self.qd = np.zeros(6)
        self.q_target = self.q.copy()
        self.T_flange_tcp = np.eye(4)
        self.payload = 0.0
        self.payload_cog = [0.0, 0.0, 0.0]
        self.robot_mode = ROBOT_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.protective_since: float | None = None
        self.runtime_state = RT_STOPPED
        self.script = None          # "rtde_control" while the uploaded control script is loaded
        self.script_state = "idle"  # idle | busy | done
        self.busy_motion: Motion | None = None
        self.async_wr_count = 0
        self.async_op_id = 0
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = [False] * 128
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.std_do = 0
        self.conf_do = 0
        self.tool_do = 0
        self.std_di = 0
        self.conf_di = 0
        self.tool_di = 0
        self.speed_slider = 1.0
        self.motion: Motion | None = None
        self._motion_q0 = None
        self._motion_q1 = None
        self._motion_T0 = None
        self._motion_T1 = None
        self.hang = False
        self.messages: list[str] = []
        self.tick_count = 0
        self.motion_commands = 0
        self.serial = "2018300001" if not self.e_series else "20205500001"

    # ------------------------------------------------------------ derived state
    def tcp_T(self, q=None) -> np.ndarray:
        return K.fk(self.m, self.q if q is None else q) @ self.T_flange_tcp

    def safety_status_bits(self) -> int:
        b = 0
        sm = self.safety_mode
        if sm == SAFETY_NORMAL:
            b |= 1
        if sm == 2:
            b |= 1 << 1
        if sm == SAFETY_PROTECTIVE:
            b |= (1 << 2) | (1 << 10)
        if sm == SAFETY_SAFEGUARD:
            b |= (1 << 4) | (1 << 10)
        if sm == SAFETY_SYSTEM_ESTOP:
            b |= (1 << 5) | (1 << 7) | (1 << 10)
        if sm == SAFETY_ROBOT_ESTOP:
            b |= (1 << 6) | (1 << 7) | (1 << 10)
        if sm == 9:
            b |= 1 << 9
        return b

    def robot_status_bits(self) -> int:
        b = 0
        if self.robot_mode in (ROBOT_POWER_ON, ROBOT_IDLE, ROBOT_RUNNING):
            b |= 1
        if self.runtime_state == RT_PLAYING:
            b |= 2
        return b

    def motion_allowed(self) -> bool:
        return self.robot_mode == ROBOT_RUNNING and self.safety_mode in (1, 2)

    # ------------------------------------------------------------ RTDE values
    def value(self, name: str, now: float):
        if name == "timestamp":
            return self.tick_count / self.freq      # controller time advances one period per cycle
        if name in ("actual_q", "target_q"):
            return list(self.q)
        if name in ("actual_qd", "target_qd"):
            return list(self.qd)
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return T_to_ur_pose(self.tcp_T())
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return self._tcp_speed
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return self.runtime_state
        if name == "robot_status_bits":
            return self.robot_status_bits()
        if name == "safety_status_bits":
            return self.safety_status_bits()
        if name == "actual_digital_input_bits":
            return self.std_di | (self.conf_di << 8) | (self.tool_di << 16)
        if name == "actual_digital_output_bits":
            return self.std_do | (self.conf_do << 8) | (self.tool_do << 16)
        if name == "speed_scaling" or name == "target_speed_fraction":
            return self.speed_slider
        if name == "payload":
            return self.payload
        if name == "payload_cog":
            return list(self.payload_cog)
        if name == "joint_mode":
            return [255 if self.robot_mode == ROBOT_RUNNING else 253] * 6
        if name == "joint_temperatures":
            return [30.0] * 6
        if name in ("actual_main_voltage", "actual_robot_voltage"):
            return 48.0 if self.robot_mode >= ROBOT_POWER_ON else 0.0
        if name == "actual_execution_time":
            return 0.3
        if name == "tool_output_voltage":
            return 24
        if name == "tool_mode":
            return 0
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_int_register_"):
            return self.in_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_double_register_"):
            return self.in_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_bit_register_"):
            return self.in_bits[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_bit_register_"):
            return False
        if name == "elbow_position":
            return list(self._elbow())
        tname, code = OUTPUT_TYPES[name]
        if code == _V6:
            return [0.0] * 6
        if code == _V3:
            return [0.0] * 3
        if code == "6i":
            return [0] * 6
        if code == "?":
            return False
        return 0.0 if code == "d" else 0

    _tcp_speed = [0.0] * 6

    def _elbow(self):
        T = np.eye(4)
        for i in range(3):
            T = T @ K._dh(float(self.q[i]), self.m.d[i], self.m.a[i], K._ALPHA[i])
        return T[:3, 3]

    def apply_input(self, name: str, value) -> None:
        if name.startswith("input_int_register_"):
            self.in_int[int(name.rsplit("_", 1)[1])] = int(value)
        elif name.startswith("input_double_register_"):
            self.in_double[int(name.rsplit("_", 1)[1])] = float(value)
        elif name.startswith("input_bit_register_"):
            self.in_bits[int(name.rsplit("_", 1)[1])] = bool(value)
        elif name == "speed_slider_fraction":
            self.speed_slider = float(min(1.0, max(0.0, value)))

    def apply_masked(self, vals: dict) -> None:
        for base, attr in (("standard_digital_output", "std_do"), ("configurable_digital_output", "conf_do"),
                           ("tool_digital_output", "tool_do")):
            if base in vals:
                mask = int(vals.get(base + "_mask", 0xFF))
                cur = getattr(self, attr)
                setattr(self, attr, (cur & ~mask) | (int(vals[base]) & mask))
        if "speed_slider_fraction" in vals and int(vals.get("speed_slider_mask", 1)) & 1:
            self.speed_slider = float(min(1.0, max(0.0, vals["speed_slider_fraction"])))
        for n, v in vals.items():
            if n.startswith("input_"):
                self.apply_input(n, v)

    # ------------------------------------------------------------ motion planning
    def _start_movej(self, q1, v, a) -> bool:
        q1 = np.asarray(q1, dtype=float)
        if not K.within_limits(self.m, q1) or not np.all(np.isfinite(q1)):
            self._runtime_error(f"movej target outside joint limits: {np.round(q1, 3).tolist()}")
            return False
        dq = np.abs(q1 - self.q)
        L = float(dq.max())
        vmax = np.asarray(self.m.max_joint_speed)
        # synchronised joints: the leading-axis speed such that no joint exceeds its own limit
        with np.errstate(divide="ignore"):
            v_eff = min(v, float(np.min(np.where(dq > 1e-9, vmax * L / np.maximum(dq, 1e-12), np.inf))))
            a_eff = min(a, float(np.min(np.where(dq > 1e-9, self.m.max_joint_accel * L / np.maximum(dq, 1e-12), np.inf))))
        self._end_motion()
        self.motion = Motion("j", L, v_eff * self.speed_slider, a_eff)
        self._motion_q0, self._motion_q1 = self.q.copy(), q1
        self.q_target = q1
        return True

    def _start_movel(self, T_tcp_target, v, a) -> bool:
        T1 = np.asarray(T_tcp_target, dtype=float)
        T0 = self.tcp_T()
        # reachability along the straight path before starting (as the controller's planner does)
        q = self.q.copy()
        for f in np.linspace(0.0, 1.0, 21)[1:]:
            qn = K.ik_near(self.m, self._interp(T0, T1, f) @ inv_T(self.T_flange_tcp), q)
            if qn is None:
                self._runtime_error("movel: target or path out of reach (inverse kinematics failed)")
                return False
            q = qn
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        ang = rotation_angle(T0[:3, :3], T1[:3, :3])
        L = max(dist, 0.2 * ang)
        self._end_motion()
        self.motion = Motion("l", L, v * self.speed_slider, a)
        self._motion_T0, self._motion_T1 = T0, T1
        self.q_target = q
        return True

    def _q_on_line(self, f: float):
        T = self._interp(self._motion_T0, self._motion_T1, f)
        return K.ik_near(self.m, T @ inv_T(self.T_flange_tcp), self.q)

    @staticmethod
    def _interp(T0, T1, f):
        from scipy.spatial.transform import Rotation, Slerp
        R = Slerp([0, 1], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))([f]).as_matrix()[0]
        return make_T(R, (1 - f) * T0[:3, 3] + f * T1[:3, 3])

    def _runtime_error(self, text: str) -> None:
        _log(f"runtime error: {text}")
        self.messages.append(text)
        self._kill_script()

    def _kill_script(self) -> None:
        self._end_motion()
        self.runtime_state = RT_STOPPED
        self.script = None
        self.busy_motion = None
        self.script_state = "idle"

    def _end_motion(self) -> None:
        """Abort the current motion (a killed move thread signals its async operation finished)."""
        if self.motion is not None:
            self._finish_async(self.motion)
        self.motion = None
        self.qd[:] = 0

    def _finish_async(self, m: Motion) -> None:
        if m.is_async and not m.async_signalled:
            m.async_signalled = True
            self._async_progress(-1)

    def _async_progress(self, value: int) -> None:
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += (value & 0x7FFF) + 32768
        self.out_int[2] = reg

    # ------------------------------------------------------------ the control script's command loop
    def _process_cmd(self, cmd: int) -> str:
        """Run one command; return 'done' (signal at once) or 'busy' (sync motion in progress)."""
        d = self.in_double
        is_async = self.in_int[1] == 1
        if cmd in (CMD_MOVEJ, CMD_MOVEL_FK, CMD_MOVEJ_IK, CMD_MOVEL):
            self.motion_commands += 1
            v, a = d[6], d[7]
            if cmd in (CMD_MOVEJ, CMD_MOVEL_FK):
                q = d[0:6]
                ok = self._start_movej(q, v, a) if cmd == CMD_MOVEJ else self._start_movel(
                    K.fk(self.m, q) @ self.T_flange_tcp, v, a)
            else:
                T = ur_pose_to_T(d[0:6])
                if cmd == CMD_MOVEL:
                    ok = self._start_movel(T, v, a)
                else:
                    qn = K.ik_near(self.m, T @ inv_T(self.T_flange_tcp), self.q)
                    ok = qn is not None and self._start_movej(qn, v, a)
                    if qn is None:
                        self._runtime_error("movej: inverse kinematics failed")
            if not ok:
                return "dead"
            if is_async:
                self.motion.is_async = True
                self._async_progress(0)
                return "done"
            self.busy_motion = self.motion
            return "busy"
        if cmd in (CMD_STOPL, CMD_STOPJ, CMD_SPEED_STOP, CMD_SERVO_STOP):
            dec = d[0] if cmd in (CMD_STOPL, CMD_STOPJ) else 10.0
            if self.motion is not None and not self.motion.done:
                self.motion.stop_decel = max(float(dec), 0.05)
                self._finish_async(self.motion)
                if cmd in (CMD_STOPL, CMD_STOPJ) and not is_async:
                    self.busy_motion = self.motion
                    return "busy"
            return "done"
        if cmd == CMD_SET_TCP:
            self.T_flange_tcp = ur_pose_to_T(d[0:6])
            return "done"
        if cmd == CMD_GET_TCP_OFFSET:
            self.out_double[0:6] = T_to_ur_pose(self.T_flange_tcp)
            return "done"
        if cmd == CMD_SET_PAYLOAD:
            self.payload, self.payload_cog = float(d[0]), [float(x) for x in d[1:4]]
            return "done"
        if cmd in (CMD_IK_ARGS, CMD_IK_DEFAULT):
            qref = d[6:12] if cmd == CMD_IK_ARGS else self.q
            qn = K.ik_near(self.m, ur_pose_to_T(d[0:6]) @ inv_T(self.T_flange_tcp), qref)
            if qn is None:
                self._runtime_error("get_inverse_kin: no solution")
                return "dead"
            self.out_double[0:6] = [float(x) for x in qn]
            return "done"
        if cmd in (CMD_FK_DEFAULT, CMD_FK_ARGS):
            q = self.q if cmd == CMD_FK_DEFAULT else d[0:6]
            self.out_double[0:6] = T_to_ur_pose(K.fk(self.m, q) @ self.T_flange_tcp)
            return "done"
        if cmd == CMD_IS_STEADY:
            self.out_int[1] = int(self.motion is None or self.motion.done)
            return "done"
        if cmd in (CMD_IS_POSE_OK, CMD_IS_JOINTS_OK):
            if cmd == CMD_IS_POSE_OK:
                ok = K.ik_near(self.m, ur_pose_to_T(d[0:6]) @ inv_T(self.T_flange_tcp), self.q) is not None
            else:
                ok = K.within_limits(self.m, d[0:6])
            self.out_int[1] = int(ok)
            return "done"
        if cmd == CMD_PROTECTIVE_STOP:
            self.protective_stop("triggered by the program")
            return "done"
        if cmd == CMD_STOP_SCRIPT:
            self._kill_script()
            return "dead"
        return "done"

    def _script_step(self) -> None:
        if self.script != "rtde_control" or self.runtime_state != RT_PLAYING:
            return
        cmd = self.in_int[0]
        if self.script_state == "busy":
            if self.busy_motion is None or self.busy_motion.done:
                self.busy_motion = None
                self.script_state = "done"
                self.out_int[0] = 2
            return
        if self.script_state == "done":
            if cmd == 0:
                self.script_state = "idle"
                self.out_int[0] = 1
            return
        if cmd == 0 or cmd in CONTINUOUS_CMDS:
            self.out_int[0] = 1
            return
        res = self._process_cmd(cmd)
        if res == "dead":
            return
        if res == "busy":
            self.script_state = "busy"
        else:
            self.script_state = "done"
            self.out_int[0] = 2

    # ------------------------------------------------------------ physics tick
    def tick(self, dt: float) -> None:
        with self.lock:
            self.tick_count += 1
            q_prev = self.q.copy()
            m = self.motion
            if m is not None:
                m.hold = self.runtime_state == RT_PAUSED or self.safety_mode == SAFETY_SAFEGUARD
                s_prev = m.s
                m.step(dt)
                if m.kind == "j":
                    self.q = self._motion_q0 + m.frac * (self._motion_q1 - self._motion_q0)
                else:
                    qn = self._q_on_line(m.frac)
                    if qn is not None and m.s > s_prev:
                        # near a singularity a straight line needs fast joints: slow down to the limits
                        ratio = float(np.max(np.abs(qn - self.q) / dt / np.asarray(self.m.max_joint_speed)))
                        if ratio > 1.0:
                            m.s = s_prev + (m.s - s_prev) / ratio
                            m.sd /= ratio
                            m.done = m.s >= m.L - 1e-12
                            qn = self._q_on_line(m.frac)
                    if qn is None:
                        self.protective_stop("inverse kinematics failed along the path")
                    else:
                        self.q = qn
                if m.done:
                    self.motion = None
                    self._finish_async(m)
            self.qd = (self.q - q_prev) / dt
            T_prev = self.tcp_T(q_prev)
            T_now = self.tcp_T()
            self._tcp_speed = [*((T_now[:3, 3] - T_prev[:3, 3]) / dt), 0.0, 0.0, 0.0]
            self._script_step()
            if self.world is not None:
                self.world.update_tool(T_now, bool(self.tool_do & 1))
                held = self.world.holding
                self.tool_di = (self.tool_di & ~1) | int(held)
            self.tick_cond.notify_all()

    # ------------------------------------------------------------ safety events
    def protective_stop(self, reason: str = "") -> None:
        with self.lock:
            if self.safety_mode in (SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP):
                return
            _log(f"protective stop {reason}")
            self.safety_mode = SAFETY_PROTECTIVE
            self.protective_since = time.monotonic()
            self._end_motion()
            self.busy_motion = None
            if self.runtime_state == RT_PLAYING:
                self.runtime_state = RT_PAUSED

    def safeguard_stop(self, on: bool) -> None:
        with self.lock:
            if self.safety_mode in (SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP, SAFETY_PROTECTIVE):
                return
            self.safety_mode = SAFETY_SAFEGUARD if on else SAFETY_NORMAL

    def estop(self, kind: str = "robot") -> None:
        with self.lock:
            self.safety_mode = SAFETY_SYSTEM_ESTOP if kind == "system" else SAFETY_ROBOT_ESTOP
            self.robot_mode = ROBOT_POWER_OFF
            self._kill_script()

    def estop_release(self) -> None:
        """The physical button is released; power and brakes stay off until the operator acts."""
        with self.lock:
            if self.safety_mode in (SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP):
                self.safety_mode = SAFETY_NORMAL

    # ------------------------------------------------------------ script upload (port 30003)
    def load_script(self, text: str) -> None:
        with self.lock:
            if "def rtde_control" in text or "rtde_control()" in text:
                if not self.motion_allowed():
                    _log("script received while motion is not allowed; not started")
                    self.messages.append("program could not start: robot not ready")
                    return
                self.script = "rtde_control"
                self.script_state = "idle"
                self.runtime_state = RT_PLAYING
                self.out_int[0] = 1
                self.in_int[0] = 0
                self._async_progress(-1)
                _log(f"rtde_control script started ({len(text)} bytes)")
            else:
                # a secondary program replaces the running one; we run the few I/O calls we know
                self._kill_script()
                for line in text.splitlines():
                    line = line.strip()
                    if line.startswith("set_tool_digital_out(") or line.startswith("set_standard_digital_out("):
                        try:
                            n, val = line[line.index("(") + 1:line.rindex(")")].split(",")
                            bit = 1 << int(n)
                            attr = "tool_do" if line.startswith("set_tool") else "std_do"
                            on = val.strip() in ("True", "true", "1")
                            setattr(self, attr, (getattr(self, attr) | bit) if on else (getattr(self, attr) & ~bit))
                        except ValueError:
                            pass

    # ------------------------------------------------------------ dashboard commands
    def dashboard(self, line: str) -> str | None:
        cmd = line.strip()
        low = cmd.lower()
        with self.lock:
            if low == "polyscopeversion":
                return ("URSoftware 5.11.1.108318 (Mar 22 2021)" if self.e_series
                        else "URSoftware 3.15.7.106331 (Mar 22 2021)")
            if low == "get serial number":
                return self.serial
            if low == "get robot model":
                return self.model_name.rstrip("e").upper()
            if low == "is in remote control":
                return "true"
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODE_NAMES[self.robot_mode]}"
            if low in ("safetystatus", "safetymode"):
                name = SAFETY_MODE_NAMES[self.safety_mode]
                return f"Safetystatus: {name}" if low == "safetystatus" else f"Safetymode: {name}"
            if low == "programstate":
                rs = {RT_PLAYING: "PLAYING", RT_PAUSED: "PAUSED"}.get(self.runtime_state, "STOPPED")
                return f"{rs} rtde_control" if self.script else f"{rs} <unnamed>"
            if low == "running":
                return f"Program running: {'true' if self.runtime_state == RT_PLAYING else 'false'}"
            if low == "get loaded program":
                return "Loaded program: <unnamed>" if self.script else "No program loaded"
            if low == "isprogramsaved":
                return "true rtde_control"
            if low == "power on":
                if self.safety_mode in (SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP):
                    return "Powering on"
                if self.robot_mode == ROBOT_POWER_OFF:
                    self.robot_mode = ROBOT_IDLE
                return "Powering on"
            if low == "power off":
                self.robot_mode = ROBOT_POWER_OFF
                self._kill_script()
                return "Powering off"
            if low == "brake release":
                if self.robot_mode == ROBOT_POWER_OFF and self.safety_mode == SAFETY_NORMAL:
                    self.robot_mode = ROBOT_IDLE
                if self.robot_mode == ROBOT_IDLE and self.safety_mode == SAFETY_NORMAL:
                    self.robot_mode = ROBOT_RUNNING
                return "Brake releasing"
            if low == "unlock protective stop":
                if self.safety_mode != SAFETY_PROTECTIVE:
                    if self.safety_mode in (SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP):
                        return "Cannot unlock protective stop, robot is in emergency stop"
                    return "Protective stop releasing"
                if time.monotonic() - (self.protective_since or 0) < 5.0:
                    return ("Cannot unlock protective stop until 5s after occurrence. "
                            "Always inspect cause of protective stop before unlocking")
                self.safety_mode = SAFETY_NORMAL
                self.protective_since = None
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("popup"):
                return "showing popup"
            if low == "play":
                if self.script and self.motion_allowed() and self.runtime_state != RT_PLAYING:
                    self.runtime_state = RT_PLAYING
                    return "Starting program"
                if self.script and self.runtime_state == RT_PLAYING:
                    return "Starting program"
                return "Failed to execute: play"
            if low == "stop":
                if self.motion is not None:
                    self.motion.stop_decel = 4.0
                self.runtime_state = RT_STOPPED
                self.script_state = "idle"
                self.busy_motion = None
                return "Stopped"
            if low == "pause":
                if self.runtime_state == RT_PLAYING:
                    self.runtime_state = RT_PAUSED
                    return "Pausing program"
                return "Failed to execute: pause"
            if low.startswith("load "):
                return f"Loading program: {cmd[5:]}"
            if low == "restart safety":
                if self.safety_mode in (SAFETY_PROTECTIVE, 8, 9):
                    self.safety_mode = SAFETY_NORMAL
                    self.robot_mode = ROBOT_POWER_OFF
                    self._kill_script()
                return "Restarting safety"
            if low == "get operational mode":
                return "NONE"
            if low in ("clear operational mode",):
                return "No longer controlling the operational mode."
            if low == "quit":
                return None
            if low == "shutdown":
                return "Shutting down"
            if low.startswith("addtolog"):
                return "Added log message"
            return f"could not understand: '{cmd}'"

    def status(self) -> dict:
        with self.lock:
            return {"model": self.model_name, "q": self.q.tolist(), "tcp_pose": T_to_ur_pose(self.tcp_T()),
                    "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
                    "runtime_state": self.runtime_state, "script": self.script, "moving": self.motion is not None,
                    "tool_do": self.tool_do, "tool_di": self.tool_di, "std_do": self.std_do,
                    "tcp_offset": T_to_ur_pose(self.T_flange_tcp), "payload": self.payload,
                    "hang": self.hang, "ticks": self.tick_count,
                    "motion_commands": self.motion_commands, "messages": self.messages[-10:]}


# ---------------------------------------------------------------- RTDE server
def _pack(ptype: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", len(payload) + 3, ptype) + payload


class RTDEConnection:
    """One RTDE client: request/reply handling and, after 'S', a streaming sender thread."""

    def __init__(self, ctl: "FakeURController", sock: socket.socket):
        self.ctl, self.sim, self.sock = ctl, ctl.sim, sock
        self.out_names: list[str] = []
        self.out_fmt = ">"
        self.out_id = 0
        self.out_freq = self.sim.freq
        self.in_recipes: dict[int, tuple[list[str], str]] = {}
        self.next_in_id = 1
        self.next_out_id = 1
        self.started = False
        self.closed = False
        self.send_lock = threading.Lock()

    def _send(self, data: bytes) -> None:
        with self.send_lock:
            self.sock.sendall(data)

    def _recv_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def serve(self) -> None:
        try:
            while not self.closed:
                size, ptype = struct.unpack(">HB", self._recv_exact(3))
                payload = self._recv_exact(size - 3) if size > 3 else b""
                while self.sim.hang and not self.closed:
                    time.sleep(0.05)
                self._handle(ptype, payload)
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            self.close()

    def _handle(self, ptype: int, payload: bytes) -> None:
        sim = self.sim
        if ptype == V_PROTO:
            self._send(_pack(V_PROTO, struct.pack(">B", 1)))
        elif ptype == V_CTRL:
            ver = (5, 11, 1, 108318) if sim.e_series else (3, 15, 7, 106331)
            self._send(_pack(V_CTRL, struct.pack(">IIII", *ver)))
        elif ptype == T_OUT:
            freq = struct.unpack(">d", payload[:8])[0]
            names = [n for n in payload[8:].decode().split(",") if n]
            types = []
            for n in names:
                if n in OUTPUT_TYPES:
                    types.append(OUTPUT_TYPES[n][0])
                else:
                    _log(f"output recipe asks for unknown field {n!r}")
                    types.append("NOT_FOUND")
            self.out_names = [n for n in names if n in OUTPUT_TYPES]
            self.out_fmt = ">" + "".join(OUTPUT_TYPES[n][1] for n in self.out_names)
            self.out_freq = min(max(freq, 1.0), sim.freq)
            self.out_id = self.next_out_id
            self.next_out_id += 1
            self._send(_pack(T_OUT, struct.pack(">B", self.out_id) + ",".join(types).encode()))
        elif ptype == T_IN:
            names = [n for n in payload.decode().split(",") if n]
            bad = [n for n in names if n not in INPUT_TYPES]
            if bad:
                _log(f"input recipe asks for unknown fields {bad}")
                types = ["NOT_FOUND" if n in bad else INPUT_TYPES[n][0] for n in names]
                self._send(_pack(T_IN, struct.pack(">B", 0) + ",".join(types).encode()))
                return
            rid = self.next_in_id
            self.next_in_id += 1
            self.in_recipes[rid] = (names, ">" + "".join(INPUT_TYPES[n][1] for n in names))
            self._send(_pack(T_IN, struct.pack(">B", rid) + ",".join(INPUT_TYPES[n][0] for n in names).encode()))
        elif ptype == T_START:
            self._send(_pack(T_START, struct.pack(">B", 1)))
            if not self.started:
                self.started = True
                threading.Thread(target=self._stream, name="rtde-stream", daemon=True).start()
        elif ptype == T_PAUSE:
            self.started = False
            self._send(_pack(T_PAUSE, struct.pack(">B", 1)))
        elif ptype == T_DATA:
            rid = payload[0]
            if rid not in self.in_recipes:
                _log(f"data package for unknown input recipe {rid}")
                return
            names, fmt = self.in_recipes[rid]
            flat = struct.unpack(fmt, payload[1:])
            vals = {}
            i = 0
            for n in names:
                code = INPUT_TYPES[n][1]
                if code == _V6:
                    vals[n] = list(flat[i:i + 6])
                    i += 6
                else:
                    vals[n] = flat[i]
                    i += 1
            with sim.lock:
                sim.apply_masked(vals)
        elif ptype == T_MSG:
            pass
        else:
            _log(f"unknown RTDE package type {ptype}")

    def _stream(self) -> None:
        sim = self.sim
        decim = max(1, int(round(sim.freq / self.out_freq)))
        last_tick = -1
        try:
            while self.started and not self.closed:
                with sim.tick_cond:
                    sim.tick_cond.wait(timeout=0.5)
                    if sim.hang or sim.tick_count == last_tick or sim.tick_count % decim:
                        continue
                    last_tick = sim.tick_count
                    now = time.monotonic()
                    flat = []
                    for n in self.out_names:
                        v = sim.value(n, now)
                        if isinstance(v, (list, tuple)):
                            flat.extend(v)
                        else:
                            flat.append(v)
                data = _pack(T_DATA, struct.pack(">B", self.out_id) + struct.pack(self.out_fmt, *flat))
                self._send(data)
        except (OSError, struct.error) as e:
            if not self.closed:
                _log(f"rtde stream ended: {e}")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.started = False
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.sock.close()
        except OSError:
            pass
        self.ctl._forget(self)


# ---------------------------------------------------------------- the process: servers + control socket
class FakeURController:
    """All servers of one fake controller on one host address."""

    def __init__(self, host: str, model: str = "ur10", world: World | None = None,
                 world_port: int = 0, control_port: int = 0, ports: tuple[int, int, int] | None = None):
        self.host = host
        self.sim = URSim(model, world)
        self.rtde_port, self.dashboard_port, self.script_port = ports or (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT)
        self._conns: set[RTDEConnection] = set()
        self._other_socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._listeners = [self._listen(self.rtde_port), self._listen(self.dashboard_port),
                           self._listen(self.script_port)]
        self.world_server = WorldServer(world, host, world_port) if world is not None else None
        self._control_sock = self._listen(control_port)
        self.control_port = self._control_sock.getsockname()[1]

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(16)
        return s

    @property
    def world_port(self) -> int | None:
        return self.world_server.address[1] if self.world_server else None

    def start(self) -> "FakeURController":
        handlers = [self._rtde_client, self._dashboard_client, self._script_client]
        for lsock, h in zip(self._listeners, handlers):
            threading.Thread(target=self._accept_loop, args=(lsock, h), daemon=True).start()
        threading.Thread(target=self._accept_loop, args=(self._control_sock, self._control_client),
                         daemon=True).start()
        if self.world_server:
            self.world_server.start()
        threading.Thread(target=self._physics, name="physics", daemon=True).start()
        return self

    def _physics(self) -> None:
        dt = 1.0 / self.sim.freq
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += dt
            self.sim.tick(dt)
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                nxt = time.monotonic()      # fell behind (loaded machine): do not try to catch up

    def _accept_loop(self, lsock, handler) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = lsock.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=handler, args=(sock,), daemon=True).start()

    def _forget(self, conn) -> None:
        with self._lock:
            self._conns.discard(conn)

    def _rtde_client(self, sock) -> None:
        conn = RTDEConnection(self, sock)
        with self._lock:
            self._conns.add(conn)
        conn.serve()

    def _track(self, sock, add=True):
        with self._lock:
            (self._other_socks.add if add else self._other_socks.discard)(sock)

    def _dashboard_client(self, sock) -> None:
        self._track(sock)
        try:
            while self.sim.hang:
                time.sleep(0.05)
            sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            f = sock.makefile("rb")
            for raw in f:
                while self.sim.hang:
                    time.sleep(0.05)
                reply = self.sim.dashboard(raw.decode(errors="replace"))
                if reply is None:
                    sock.sendall(b"Disconnected\n")
                    break
                sock.sendall((reply + "\n").encode())
        except OSError:
            pass
        finally:
            self._track(sock, False)
            sock.close()

    def _script_client(self, sock) -> None:
        self._track(sock)
        buf = b""
        sock.settimeout(0.2)
        try:
            while not self._stop.is_set():
                try:
                    chunk = sock.recv(65536)
                except socket.timeout:
                    chunk = None
                if chunk == b"":
                    break
                if chunk:
                    buf += chunk
                    continue
                if buf:     # a pause in the byte stream ends one program
                    self.sim.load_script(buf.decode(errors="replace"))
                    buf = b""
        except OSError:
            pass
        finally:
            if buf:
                self.sim.load_script(buf.decode(errors="replace"))
            self._track(sock, False)
            sock.close()

    # ------------------------------------------------------------ fault injection
    def drop_connections(self, everything: bool = False) -> int:
        """Close the RTDE client connections (and, with everything=True, dashboard and script ones)."""
        with self._lock:
            conns = list(self._conns)
            others = list(self._other_socks) if everything else []
        for c in conns:
            c.close()
        for s in others:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        return len(conns)

    def handle_control(self, req: dict) -> dict:
        op = req.get("op")
        sim = self.sim
        if op == "ping":
            return {"ok": True}
        if op == "status":
            return {"ok": True, "status": sim.status()}
        if op == "protective_stop":
            sim.protective_stop("injected")
        elif op == "safeguard_stop":
            sim.safeguard_stop(True)
        elif op == "safeguard_release":
            sim.safeguard_stop(False)
        elif op == "estop":
            sim.estop(req.get("kind", "robot"))
        elif op == "estop_release":
            sim.estop_release()
        elif op == "clear_protective_stop":
            with sim.lock:      # test shortcut: as an operator's unlock, without the 5 s wait
                if sim.safety_mode == SAFETY_PROTECTIVE:
                    sim.safety_mode = SAFETY_NORMAL
                    sim.protective_since = None
        elif op == "drop_connections":
            return {"ok": True, "dropped": self.drop_connections()}
        elif op == "hang":
            sim.hang = bool(req.get("on", True))
        elif op == "set_tool_input":
            with sim.lock:
                bit = 1 << int(req.get("n", 0))
                sim.tool_di = (sim.tool_di | bit) if req.get("value", True) else (sim.tool_di & ~bit)
        elif op == "set_joints":
            with sim.lock:
                sim.q = np.asarray(req["q"], dtype=float)
                sim.motion = None
        else:
            return {"ok": False, "error": f"unknown op {op!r}"}
        return {"ok": True, "status": sim.status()}

    def _control_client(self, sock) -> None:
        try:
            f = sock.makefile("rwb")
            for line in f:
                try:
                    resp = self.handle_control(json.loads(line))
                except Exception as e:  # a bad request must not kill the server
                    resp = {"ok": False, "error": str(e)}
                f.write((json.dumps(resp) + "\n").encode())
                f.flush()
        except OSError:
            pass
        finally:
            sock.close()

    def close(self) -> None:
        self._stop.set()
        for s in [*self._listeners, self._control_sock]:
            try:
                s.close()
            except OSError:
                pass
        self.drop_connections(everything=True)
        if self.world_server:
            self.world_server.close()


# ---------------------------------------------------------------- client helper
FAULTS = ("protective_stop", "clear_protective_stop", "safeguard_stop", "safeguard_release", "estop",
          "estop_release", "drop_connections", "hang", "unhang", "status", "ping")


def inject(host: str, port: int, op: str, timeout: float = 5.0, **kw) -> dict:
    """Send one control request to a running fake controller; returns its JSON reply.

    ops: protective_stop, clear_protective_stop (test shortcut: unlock without the 5 s wait),
    safeguard_stop, safeguard_release, estop (kind=robot|system), estop_release,
    drop_connections, hang (on=True|False), status, ping, set_tool_input (n, value), set_joints (q)."""
    if op == "unhang":
        op, kw = "hang", {**kw, "on": False}
    with socket.create_connection((host, port), timeout=timeout) as s:
        f = s.makefile("rwb")
        f.write((json.dumps({"op": op, **kw}) + "\n").encode())
        f.flush()
        line = f.readline()
    if not line:
        raise ConnectionError("fake UR controller closed the control connection")
    return json.loads(line)


# ---------------------------------------------------------------- CLI
def _world_from_config(path: str | None) -> World:
    from cellctl.config import SimWorldConfig, load_config
    if path:
        return World.from_config(load_config(path).sim.world)
    return World.from_config(SimWorldConfig())


def main(argv=None) -> int:
    from cellctl.procs import bind_to_parent
    bind_to_parent()
    p = argparse.ArgumentParser(prog="cellctl sim ur", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="loopback address to serve on (ports are fixed)")
    p.add_argument("--model", choices=["ur10", "ur10e"], default=None, help="arm model (config sim.ur.model or ur10)")
    p.add_argument("--config", help="cell YAML: its sim.world builds the world, sim.ur gives the model")
    p.add_argument("--world-port", type=int, default=0, help="world server port (0 = free port)")
    p.add_argument("--control-port", type=int, default=0, help="fault-injection port (0 = free port)")
    p.add_argument("--no-world", action="store_true", help="run without a world (no boxes, no world server)")
    p.add_argument("--joints", type=float, nargs=6, metavar="Q", help="initial joint positions, rad")
    p.add_argument("--inject", choices=FAULTS, help="client mode: send a fault to a running fake and exit")
    p.add_argument("--kind", choices=["robot", "system"], default="robot", help="e-stop kind for --inject estop")
    args = p.parse_args(argv)

    if args.inject:
        if not args.control_port:
            print("--inject needs --control-port of the running fake", file=sys.stderr)
            return 2
        kw = {"kind": args.kind} if args.inject == "estop" else {}
        try:
            resp = inject(args.host, args.control_port, args.inject, **kw)
        except OSError as e:
            print(f"cannot reach the fake controller at {args.host}:{args.control_port}: {e}", file=sys.stderr)
            return 3
        print(json.dumps(resp))
        return 0 if resp.get("ok") else 2

    model = args.model
    try:
        world = None if args.no_world else _world_from_config(args.config)
        if model is None and args.config:
            from cellctl.config import load_config
            model = load_config(args.config).sim.ur.model
    except Exception as e:
        print(f"bad config: {e}", file=sys.stderr)
        return 2
    model = model or "ur10"
    try:
        ctl = FakeURController(args.host, model, world, args.world_port, args.control_port)
    except OSError as e:
        print(f"cannot listen on {args.host}: {e}", file=sys.stderr)
        return 2
    if args.joints:
        ctl.sim.q = np.asarray(args.joints, dtype=float)
    ctl.start()
    if ctl.world_port is not None:
        print(f"WORLD_PORT {ctl.world_port}", flush=True)
    print(f"CONTROL_PORT {ctl.control_port}", flush=True)
    print("READY", flush=True)
    _log(f"{model} on {args.host} (RTDE {ctl.rtde_port}, dashboard {ctl.dashboard_port}, "
         f"script {ctl.script_port}) at {ctl.sim.freq:.0f} Hz")
    StopSignal().wait()
    ctl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
