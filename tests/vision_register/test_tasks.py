"""locate / pick_pin tasks: params checks, pose in the base frame, a pick through the Modbus robot
simulator and the Robotiq simulator (real protocols on loopback / pty)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from cellctl.config import Config, ModbusRobotConfig, RobotiqConfig, WorkspaceConfig
from cellctl.frame import Frame
from cellctl.tasks.base import TaskContext
from cellctl.tasks.locate import LocateTask
from cellctl.tasks.pick_pin import PickPinTask, pin_grasp
from cellctl.vision import models as Mo

REPO = Path(__file__).resolve().parents[2]
MAP = REPO / "config" / "examples" / "hans_plc_map.yaml"


@pytest.fixture(scope="module")
def pin_case(tmp_path_factory):
    d = tmp_path_factory.mktemp("pin")
    mesh = Mo.pin_shaft()
    mm = o3d.geometry.TriangleMesh(mesh).scale(1000.0, center=(0, 0, 0))
    mm.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(d / "pin.stl"), mm)
    sc = Mo.synthetic_scene(mesh, seed=2, noise_sigma=0.0008, outlier_fraction=0.01)
    # base frame chosen so that the pin stands upright 0.25 m below the arm's home tool position
    T_base_pin = np.eye(4)
    T_base_pin[:3, 3] = [-0.45, -0.10, 0.25]
    T_base_camera = T_base_pin @ np.linalg.inv(sc.T_camera_model)
    return d / "pin.stl", sc, T_base_camera, T_base_pin


def _config(tmp_path):
    cfg = Config(workspace=WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0),
                 tasks={"extra": {"locate": {"cache_dir": str(tmp_path / "cache")},
                                  "pick_pin": {"cache_dir": str(tmp_path / "cache")}}})
    return cfg


def _ctx(cfg, params, frame, T_base_camera, robot=None, gripper=None):
    steps, items = [], []

    def step(name, detail, fn):
        steps.append(name)
        return fn()

    ctx = TaskContext(task_id="t1", params=params, config=cfg, robot=robot, gripper=gripper,
                      T_base_camera=T_base_camera, step=step, report=items.append)
    ctx.frame = frame
    return ctx, steps, items


def test_params_are_checked(pin_case, tmp_path):
    cfg = _config(tmp_path)
    model = str(pin_case[0])
    assert LocateTask.validate_params({"model": model}, cfg) == {"model": model, "units": "auto",
                                                                  "min_confidence": 0.35, "seed": 0}
    for bad in ({}, {"model": str(tmp_path / "none.stl")}, {"model": model, "units": "inch"},
                {"model": model, "colour": 1}, {"model": str(REPO / "README.md")},
                {"model": model, "min_confidence": 2}):
        with pytest.raises(ValueError):
            LocateTask.validate_params(bad, cfg)
    with pytest.raises(ValueError, match="approach"):
        PickPinTask.validate_params({"model": model, "approach": -1}, cfg)
    with pytest.raises(ValueError, match="place_pose"):
        PickPinTask.validate_params({"model": model, "place_pose": [1, 2]}, cfg)


def test_locate_reports_the_pose_in_the_base_frame(pin_case, tmp_path):
    model, sc, T_base_camera, T_base_pin = pin_case
    cfg = _config(tmp_path)
    params = LocateTask.validate_params({"model": str(model)}, cfg)
    frame = Frame(points=sc.points.astype(np.float32), stamp=time.time(), camera_id="cam")
    ctx, steps, items = _ctx(cfg, params, frame, T_base_camera)
    task = LocateTask(ctx)
    p = task.perceive(ctx)
    assert p.ok, p.reason
    r = task.execute(ctx, p)
    assert r.ok and task.done(ctx) and len(items) == 1 and steps == []
    T = np.array(items[0]["T_base_model"])
    assert np.linalg.norm(T[:3, 3] - T_base_pin[:3, 3]) < 0.001           # top-face centre
    assert T[2, 2] > np.cos(np.radians(1.0))                              # axis up
    assert {"fitness", "rmse", "confidence"} <= set(items[0])


def test_locate_without_the_part_fails_the_perception(pin_case, tmp_path):
    model, sc, T_base_camera, _ = pin_case
    cfg = _config(tmp_path)
    params = LocateTask.validate_params({"model": str(model)}, cfg)
    keep = sc.labels != 0                                                 # the pin removed from the scan
    frame = Frame(points=sc.points[keep].astype(np.float32), stamp=time.time(), camera_id="cam")
    ctx, _, items = _ctx(cfg, params, frame, T_base_camera)
    p = LocateTask(ctx).perceive(ctx)
    assert not p.ok and "credible" in p.reason and items == []


def test_locate_on_a_view_collapsed_to_one_spot_fails_the_perception(pin_case, tmp_path):
    # a blocked view whose points all lie within a fraction of a millimetre: a failed perception
    # with a reason, not an internal error (no normals, no features) that would fault the cell
    model, _sc, T_base_camera, _ = pin_case
    cfg = _config(tmp_path)
    params = LocateTask.validate_params({"model": str(model)}, cfg)
    P = np.full((500, 3), [0.1, 0.0, 0.8]) + 1e-7 * np.random.default_rng(0).normal(size=(500, 3))
    frame = Frame(points=P.astype(np.float32), stamp=time.time(), camera_id="cam")
    ctx, _, items = _ctx(cfg, params, frame, T_base_camera)
    p = LocateTask(ctx).perceive(ctx)
    assert not p.ok and "need at least 10" in p.reason and items == []


@pytest.fixture
def arm_and_gripper():
    from cellctl.drivers.gripper.robotiq_rtu import RobotiqGripper
    from cellctl.drivers.robot.modbus import ModbusRobot, load_register_map
    from cellctl.drivers.sim.modbus_robot import ModbusRobotServer, ModbusRobotSim
    from cellctl.drivers.sim.robotiq import PtyServer, RobotiqSim

    sim = ModbusRobotSim(load_register_map(MAP))
    srv = ModbusRobotServer(sim).start()
    ws = WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0)
    robot = ModbusRobot("arm", ModbusRobotConfig(type="modbus", port=srv.port, register_map=str(MAP),
                                                 poll_period=0.01, timeout=1.0), workspace=ws)
    gsim = RobotiqSim(activation_time=0.05, object_width_mm=60.0)
    pty = PtyServer(gsim).start()
    grip = RobotiqGripper("gripper", RobotiqConfig(type="robotiq_rtu", port=pty.path, poll_period=0.01))
    robot.configure()
    robot.activate()
    grip.configure()
    grip.activate()
    yield robot, grip, gsim
    grip.shutdown()
    robot.shutdown()
    pty.close()
    srv.close()


def test_pick_pin_grasps_along_the_axis(pin_case, tmp_path, arm_and_gripper):
    robot, grip, _ = arm_and_gripper
    model, sc, T_base_camera, T_base_pin = pin_case
    cfg = _config(tmp_path)
    params = PickPinTask.validate_params({"model": str(model), "approach": 0.05, "lift": 0.05, "speed": 0.5,
                                          "approach_speed": 0.3, "accel": 1.0}, cfg)
    frame = Frame(points=sc.points.astype(np.float32), stamp=time.time(), camera_id="cam")
    ctx, steps, items = _ctx(cfg, params, frame, T_base_camera, robot, grip)
    task = PickPinTask(ctx)
    p = task.perceive(ctx)
    assert p.ok, p.reason
    r = task.execute(ctx, p)
    assert r.ok, r.reason
    assert steps == ["open", "approach", "descend", "grip", "lift"]
    item = items[0]
    assert item["held"] is True
    G = np.array(item["T_base_tool_grasp"])
    want = pin_grasp(T_base_pin, params["grasp_depth"])
    assert np.linalg.norm(G[:3, 3] - want[:3, 3]) < 0.0015
    assert G[2, 2] < -0.999                                               # tool z down the pin axis
    lifted = robot.tcp_pose()
    assert abs(lifted[2, 3] - (G[2, 3] + 0.05)) < 0.002                   # ended at the lift pose


def test_pick_pin_refuses_a_pin_outside_the_workspace(pin_case, tmp_path, arm_and_gripper):
    robot, grip, _ = arm_and_gripper
    model, sc, T_base_camera, _ = pin_case
    cfg = _config(tmp_path)
    params = PickPinTask.validate_params({"model": str(model)}, cfg)
    far = np.eye(4)
    far[0, 3] = 3.0                                                       # the camera 3 m further away
    frame = Frame(points=sc.points.astype(np.float32), stamp=time.time(), camera_id="cam")
    ctx, steps, _ = _ctx(cfg, params, frame, far @ T_base_camera, robot, grip)
    before = robot.tcp_pose()
    task = PickPinTask(ctx)
    r = task.execute(ctx, task.perceive(ctx))
    assert not r.ok and "outside workspace" in r.reason
    assert steps == [] and np.allclose(robot.tcp_pose(), before, atol=1e-4)


def test_prepared_model_is_kept_per_file_and_redone_when_the_file_changes(tmp_path):
    # the task locates the same workpiece again without re-reading or re-preparing it; a model
    # file rewritten in place (another part under the same name) is prepared again
    from cellctl.tasks.locate import _prepared_model
    from cellctl.vision.register import LocateOptions

    path = tmp_path / "part.ply"
    small = Mo._box(0.05, 0.03, 0.02, (0, 0, 0))
    small.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(path), small)
    opt = LocateOptions()
    first = _prepared_model(str(path), "m", tmp_path / "cache", opt)
    again = _prepared_model(str(path), "m", tmp_path / "cache", opt)
    assert all(a is b for a, b in zip(first, again))
    large = Mo._box(0.10, 0.06, 0.04, (0, 0, 0))
    large.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(path), large)
    other = _prepared_model(str(path), "m", tmp_path / "cache", opt)
    assert other[0] is not first[0]
    assert other[0].diameter == pytest.approx(2.0 * first[0].diameter, rel=0.02)
