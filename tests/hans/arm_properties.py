"""Properties both Han's arm transports must keep, written once for tests/hans and tests/modbus_robot.

The vendor TCP protocol (tests/hans) and a PLC over Modbus (tests/modbus_robot) call these checks
with a probe of their fake, which tells what the fake controller saw: ``motions()`` (motions it
accepted so far), ``snapshot()`` / ``assert_unchanged(snapshot)`` (arm state a refused command must
not touch) and ``requested()`` (every tool target T_base (4x4, metres) it was sent).
"""
from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from cellctl.config import WorkspaceConfig
from cellctl.drivers.base import SafetyState
from cellctl.errors import DeviceFault, MotionRefused

# a sideways tool (z axis horizontal): outside any downward cone of less than 90 deg
SIDEWAYS = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
# the arm's dexterous zone, for the random-target property
DEXTEROUS = WorkspaceConfig(min=[-0.7, -0.5, 0.1], max=[-0.1, 0.4, 0.7], tool_cone_deg=45.0)


def offset(T, dx=0.0, dy=0.0, dz=0.0):
    """T moved by (dx, dy, dz) metres in the base frame."""
    T2 = T.copy()
    T2[:3, 3] += [dx, dy, dz]
    return T2


def free_port() -> int:
    """A loopback TCP port nobody listens on (bound, then released)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# move_l targets every transport must refuse before anything reaches the controller
BAD_TARGETS = {
    "below floor": lambda T: offset(T, dz=-0.6),
    "outside x": lambda T: offset(T, dx=1.5),
    "far outside x": lambda T: offset(T, dx=2.0),
    "tool sideways": lambda T: T @ SIDEWAYS,
    "nan": lambda T: np.full((4, 4), np.nan),
    "inf": lambda T: np.full((4, 4), np.inf),
    "scaled": lambda T: np.diag([2.0, 2.0, 2.0, 1.0]) @ T,          # not a rigid transform
    "stretched z": lambda T: T @ np.diag([1.0, 1.0, 3.0, 1.0]),     # not a rigid transform
    "ragged list": lambda T: [[1, 2], [3]],                          # malformed
    "string": lambda T: "home",                                      # malformed
}


def check_refused_target_never_sent(robot, probe, make_target, *, settle: float = 0.0,
                                    after_dz: float = -0.02, after_speed: float = 0.2) -> None:
    """A bad move_l target raises MotionRefused, leaves the controller untouched, and the arm still
    moves afterwards (``settle`` s waited before comparing, for a fake that ticks on its own)."""
    before, n_before = probe.snapshot(), probe.motions()
    with pytest.raises(MotionRefused):
        robot.move_l(make_target(robot.tcp_pose()), speed=0.2)
    if settle:
        time.sleep(settle)
    probe.assert_unchanged(before)
    assert probe.motions() == n_before
    robot.move_l(offset(robot.tcp_pose(), dz=after_dz), speed=after_speed)     # still usable
    assert probe.motions() == n_before + 1


def check_move_l_timing(robot, T1, *, speed: float, accel: float) -> float:
    """move_l to T1 reaches it (position 0.1 mm, rotation 1e-4) no faster than the rest-to-rest
    trapezoid allows and without hanging; returns the time it took (s)."""
    d = float(np.linalg.norm(T1[:3, 3] - robot.tcp_pose()[:3, 3]))     # path length, m
    expected = d / speed + speed / accel
    t = time.monotonic()
    robot.move_l(T1, speed=speed, accel=accel)
    took = time.monotonic() - t
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4
    assert np.allclose(robot.tcp_pose()[:3, :3], T1[:3, :3], atol=1e-4)
    assert 0.9 * expected < took < 2 * expected + 1.0    # never faster than the profile; no hang
    return took


def check_stop_from_another_thread(robot, failure, *, still_tol: float) -> None:
    """stop() from another thread ends a blocking move_l early with ``failure`` ("stopped"); the
    arm stays where it stopped (within ``still_tol`` metres) and reports not moving."""
    T0 = robot.tcp_pose()
    T1 = offset(T0, 0.25, 0.0, 0.0)
    threading.Timer(0.4, robot.stop).start()
    t = time.monotonic()
    with pytest.raises(failure, match="stopped"):
        robot.move_l(T1, speed=0.2, accel=1.0)
    assert time.monotonic() - t < 1.2                 # the move alone would take 1.45 s
    x = robot.tcp_pose()[0, 3]
    assert T0[0, 3] + 0.01 < x < T1[0, 3] - 0.05
    time.sleep(0.2)
    assert abs(robot.tcp_pose()[0, 3] - x) < still_tol     # really stopped
    assert not robot.is_moving()


def check_estop_during_move(robot, inject, release, *, match: str) -> None:
    """An e-stop ``inject``-ed during a move ends it at once with DeviceFault (``match``); while it
    lasts, motion and activate() are refused and the arm stays put; after ``release`` the arm is
    activated again and reaches the target."""
    T1 = offset(robot.tcp_pose(), 0.2, 0.0, -0.1)
    threading.Timer(0.3, inject).start()
    t = time.monotonic()
    with pytest.raises(DeviceFault, match=match):
        robot.move_l(T1, speed=0.2, accel=1.0)
    assert time.monotonic() - t < 1.1                 # the move alone would take 1.3 s
    assert robot.safety() is SafetyState.ESTOP
    pose_stopped = robot.tcp_pose()
    with pytest.raises(DeviceFault, match="emergency stop"):
        robot.move_l(T1, speed=0.2)
    with pytest.raises(DeviceFault, match="emergency stop"):
        robot.activate()
    assert np.allclose(robot.tcp_pose(), pose_stopped, atol=1e-6)
    release()
    robot.activate()
    robot.move_l(T1, speed=0.5, accel=2.0)
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T1[:3, 3]) < 1e-4


def check_error_during_move(robot, inject, failure, code: int):
    """A controller error ``inject``-ed during a move ends it with ``failure`` carrying ``code``;
    returns the exception for transport-specific checks."""
    threading.Timer(0.2, inject).start()
    with pytest.raises(failure) as e:
        robot.move_l(offset(robot.tcp_pose(), 0.2, 0, -0.1), speed=0.2)
    assert e.value.code == code
    return e.value


def check_random_targets_stay_in_workspace(robot, probe, *, seed: int, corrupt_every: int, corrupt,
                                           controller_failure=()) -> None:
    """Property: of 10,000 random move_l targets (random position and orientation, every
    ``corrupt_every``-th spoiled by ``corrupt(T, i)``), every one the controller received lies in
    the workspace, and every refused one was never sent. A refusal by the controller itself
    (MotionRefused with a ``code``, or ``controller_failure``, after which the arm is reset)
    counts as sent."""
    from scipy.spatial.transform import Rotation

    from cellctl.safety import check_target
    ws = DEXTEROUS
    robot.workspace = ws
    rng = np.random.default_rng(seed)
    n = 10_000
    down = Rotation.from_rotvec([np.pi, 0, 0])
    Rs = np.concatenate([Rotation.random(n // 2, random_state=rng).as_matrix(),
                         (Rotation.from_rotvec(rng.normal(scale=0.6, size=(n - n // 2, 3))) * down).as_matrix()])
    ps = rng.uniform([-1.5, -1.5, -0.6], [1.5, 1.5, 1.4], size=(n, 3))
    sent = 0
    for i in range(n):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rs[i], ps[i]
        if i % corrupt_every == 0:
            corrupt(T, i)
        try:
            robot.move_l(T, speed=0.5, accel=2.0, wait=False)
        except MotionRefused as e:
            sent += hasattr(e, "code")          # refused by the controller itself (IK, joint limits)
            continue
        except controller_failure:              # sent, but the controller found no IK solution
            robot.reset()
            sent += 1
            continue
        sent += 1
        robot.stop()
    requested = probe.requested()
    assert sent == len(requested) and sent >= 10, sent
    for T in requested:
        check_target(T, ws)                 # raises if anything outside was ever sent
def half_turn_workspace() -> WorkspaceConfig:
    """The cell's half x <= 0 (something stands at x > 0), tool pointing down within 45 deg."""
    return WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[0.0, 1.0, 1.0], tool_cone_deg=45.0)


def check_joint_path_leaving_workspace_refused(robot, probe) -> None:
    """A joint move whose end pose lies in the workspace but whose joint-interpolated path sweeps
    out of it (the base turned 340 deg through x > 0) is refused and never sent; the same pose
    reached the short way (-20 deg) is allowed."""
    robot.workspace = half_turn_workspace()
    q0 = robot.joints()
    n_before, sent_before = probe.motions(), len(probe.requested())
    with pytest.raises(MotionRefused, match="path"):
        robot.move_j(q0 + np.radians([340, 0, 0, 0, 0, 0]), speed=1.0, accel=3.0)
    assert probe.motions() == n_before and len(probe.requested()) == sent_before
    q1 = q0 + np.radians([-20, 0, 0, 0, 0, 0])
    robot.move_j(q1, speed=1.0, accel=3.0)
    assert probe.motions() == n_before + 1
    assert np.max(np.abs(robot.joints() - q1)) < math.radians(0.01)


def check_linear_path_leaving_cone_refused(robot, probe) -> None:
    """A move_l whose end orientation lies in the tool cone but whose way there (orientation by
    slerp) tilts the tool out of it is refused and never sent: from a tool tilted 40 deg, a turn of
    130 deg about an axis 20 deg off the vertical ends 42 deg off it but passes 49 deg (cone 45)."""
    from scipy.spatial.transform import Rotation

    from cellctl.safety import check_target
    robot.workspace = WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0)
    q = robot.joints()
    q[4] += math.radians(40)                          # wrist: tool 40 deg off the vertical
    robot.move_j(q, speed=1.0, accel=3.0)
    T0 = robot.tcp_pose()
    z0 = T0[:3, 2]
    tilt_dir = math.atan2(z0[1], z0[0])               # where the tool leans, seen from above
    axis_dir = tilt_dir - math.radians(135)
    axis = Rotation.from_rotvec(math.radians(20) * np.array([math.cos(axis_dir), math.sin(axis_dir), 0.0])).apply(
        [0.0, 0.0, -1.0])
    T1 = T0.copy()
    T1[:3, :3] = Rotation.from_rotvec(math.radians(130) * axis).as_matrix() @ T0[:3, :3]
    check_target(T1, robot.workspace)                 # the end itself is allowed
    n_before, sent_before = probe.motions(), len(probe.requested())
    with pytest.raises(MotionRefused, match="path"):
        robot.move_l(T1, speed=0.2)
    assert probe.motions() == n_before and len(probe.requested()) == sent_before
    robot.move_l(offset(T0, dz=-0.02), speed=0.2)     # still usable
    assert probe.motions() == n_before + 1
