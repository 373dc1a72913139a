"""URRobot through the unmodified ur-rtde against the fake controller: timing, targets, stop, refusals, tool I/O."""
import math
import time

import numpy as np
import pytest

from cellctl.config import URToolIOConfig
from cellctl.drivers.gripper.ur_tool_io import URToolIOGripper
from cellctl.drivers.robot.ur_rtde import MotionStopped, URRobot
from cellctl.drivers.sim import ur_kinematics as K
from cellctl.drivers.sim.world import WorldClient
from cellctl.errors import MotionRefused
from cellctl.geometry import make_T, ur_pose_to_T
from ur_fake import WORKSPACE, start_fake, stop_fake, ur_config

HOST = "127.0.0.10"
DOWN = np.diag([1.0, -1.0, -1.0])     # tool z pointing down


@pytest.fixture(scope="module")
def cell():
    fake = start_fake(HOST, "ur10")
    robot = URRobot("arm", ur_config(HOST), WORKSPACE)
    robot.configure()
    robot.activate()
    yield fake, robot
    robot.shutdown()
    stop_fake(fake)


def trapezoid_time(d, v, a):
    return d / v + v / a if d > v * v / a else 2 * math.sqrt(d / a)


def test_move_l_takes_profile_time_and_ends_at_target(cell):
    fake, robot = cell
    T0 = robot.tcp_pose()
    T1 = T0.copy()
    T1[:3, 3] += [0.1, -0.2, -0.2]
    d = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    t = time.monotonic()
    robot.move_l(T1, speed=0.5, accel=1.0)
    dt = time.monotonic() - t
    expect = trapezoid_time(d, 0.5, 1.0)
    assert 0.9 * expect < dt < 3.0 * expect + 0.5
    T = robot.tcp_pose()
    assert np.linalg.norm(T[:3, 3] - T1[:3, 3]) < 1e-3
    # actual_TCP_pose = FK(actual_q) with the configured TCP offset, on the fake's side too
    np.testing.assert_allclose(K.fk(robot.model, robot.joints()) @ ur_pose_to_T([0, 0, 0.1, 0, 0, 0]), T, atol=1e-6)
    np.testing.assert_allclose(ur_pose_to_T(fake.status()["tcp_pose"]), T, atol=1e-6)
    assert fake.status()["tcp_offset"][2] == pytest.approx(0.1)
    assert fake.status()["payload"] == pytest.approx(1.0)


def test_move_j_respects_joint_speed_limit(cell):
    fake, robot = cell
    q0 = robot.joints()
    q1 = q0 + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.3])
    t = time.monotonic()
    robot.move_j(q1, speed=1.5, accel=3.0)
    dt = time.monotonic() - t
    # UR10 base joint: 120 deg/s cap below the requested 1.5 rad/s
    expect = trapezoid_time(0.8, math.radians(120), 3.0)
    assert 0.9 * expect < dt < 3.0 * expect + 0.5
    np.testing.assert_allclose(robot.joints(), q1, atol=1e-6)
    robot.move_j(q0, speed=1.5, accel=3.0)


def test_async_move_returns_at_once_and_stop_halts_it(cell):
    fake, robot = cell
    T0 = robot.tcp_pose()
    T1 = T0.copy()
    T1[2, 3] -= 0.4
    t = time.monotonic()
    robot.move_l(T1, speed=0.2, accel=1.0, wait=False)
    assert time.monotonic() - t < 0.5            # returns without waiting for the 2 s move
    time.sleep(0.6)
    assert robot.is_moving()
    t = time.monotonic()
    robot.stop()
    assert time.monotonic() - t < 0.2           # stop never blocks (generous: shared, loaded machine)
    with pytest.raises(MotionStopped):
        robot.wait(5.0)
    assert time.monotonic() - t < 2.0
    time.sleep(0.1)
    z = robot.tcp_pose()[2, 3]
    assert T1[2, 3] + 0.1 < z < T0[2, 3] - 0.01  # halted part-way
    assert not robot.is_moving()
    robot.move_l(T0, speed=0.5, accel=1.0)      # still usable
    assert np.linalg.norm(robot.tcp_pose()[:3, 3] - T0[:3, 3]) < 1e-3


def test_refused_targets_are_never_sent(cell):
    fake, robot = cell
    while robot.is_moving():
        time.sleep(0.05)
    before = fake.status()
    T = robot.tcp_pose()
    outside = T.copy()
    outside[2, 3] = 1.5                          # above the workspace
    tilted = T.copy()
    tilted[:3, :3] = make_T(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]))[:3, :3]   # tool z horizontal
    far = T.copy()
    far[:3, 3] = [1.25, 1.25, 1.0]               # inside the box, out of the UR10's reach
    nan = T.copy()
    nan[0, 3] = float("nan")
    for target, why in ((outside, "outside workspace"), (tilted, "deg from the allowed"), (far, "out of reach"),
                        (nan, "finite")):
        with pytest.raises(MotionRefused, match=why):
            robot.move_l(target)
    with pytest.raises(MotionRefused, match="over the cap"):
        robot.move_l(T, speed=5.0)
    with pytest.raises(MotionRefused, match="joint limits"):
        robot.move_j([0, 0, 0, 0, 0, 7.0])
    with pytest.raises(MotionRefused, match="6 finite"):
        robot.move_j([0, 0, float("inf"), 0, 0, 0])
    with pytest.raises(MotionRefused, match="4x4"):
        robot.move_l("home")
    with pytest.raises(MotionRefused, match="finite 4x4"):
        robot.move_l(np.eye(3))
    after = fake.status()
    assert after["motion_commands"] == before["motion_commands"]
    np.testing.assert_allclose(after["tcp_pose"], before["tcp_pose"], atol=1e-9)


def test_10000_random_targets_outside_are_never_commanded(cell):
    fake, robot = cell
    before = fake.status()["motion_commands"]
    rng = np.random.default_rng(3)
    lo, hi = np.array(WORKSPACE.min), np.array(WORKSPACE.max)
    n = refused = 0
    while n < 10000:
        # positions around the box (many near its faces) and random orientations
        p = rng.uniform(lo - 0.3, hi + 0.3)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        if np.linalg.det(R) < 0:
            R[:, 0] *= -1
        T = make_T(R, p)
        inside_box = bool(np.all(p >= lo) and np.all(p <= hi))
        cone_ok = math.degrees(math.acos(np.clip(R[:, 2] @ np.array([0, 0, -1.0]), -1, 1))) <= WORKSPACE.tool_cone_deg
        if inside_box and cone_ok:
            continue                              # only targets that must be refused
        n += 1
        with pytest.raises(MotionRefused):
            robot.move_l(T)
        refused += 1
    assert refused == 10000
    assert fake.status()["motion_commands"] == before


def test_vacuum_pick_through_tool_io_carries_a_box(cell):
    fake, robot = cell
    grip = URToolIOGripper("cup", URToolIOConfig(type="ur_tool_io", output=0, vacuum_sensor_input=0,
                                                 settle_time=0.3), robot)
    grip.configure()
    world = WorldClient(HOST, fake.world_port)
    snap = world.snapshot()
    top = [b for b in snap["boxes"] if b["state"] == "pallet"]
    zmax = max(np.asarray(b["T"])[2, 3] for b in top)
    box = next(b for b in top if np.asarray(b["T"])[2, 3] == zmax)
    Tb = np.asarray(box["T"])
    top_c = (Tb @ np.array([0, 0, box["size"][2] / 2, 1]))[:3]
    above = make_T(DOWN, top_c + [0, 0, 0.15])
    robot.move_l(above, speed=0.8, accel=1.5)
    robot.move_l(make_T(DOWN, top_c), speed=0.2, accel=1.0)
    res = grip.grip()
    assert res.holding, res.detail
    assert robot.tool_digital_out(0) and grip.holding()
    robot.move_l(make_T(DOWN, top_c + [0, 0, 0.3]), speed=0.5, accel=1.0)
    carried = next(b for b in world.snapshot()["boxes"] if b["id"] == box["id"])
    assert carried["state"] == "carried"
    assert np.asarray(carried["T"])[2, 3] == pytest.approx(Tb[2, 3] + 0.3, abs=2e-3)
    grip.open()
    assert not grip.holding()
    placed = next(b for b in world.snapshot()["boxes"] if b["id"] == box["id"])
    assert placed["state"] == "placed"
    world.close()


def test_grip_in_the_air_reports_no_part(cell):
    fake, robot = cell
    grip = URToolIOGripper("cup", URToolIOConfig(type="ur_tool_io", output=0, vacuum_sensor_input=0,
                                                 settle_time=0.2), robot)
    res = grip.grip()
    assert not res.holding
    grip.open()
