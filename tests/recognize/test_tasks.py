"""The recognize and pick tasks on frames served by the replay camera driver (a synthetic bin
recorded as a PCD), with a known T_base_camera."""
from __future__ import annotations

import numpy as np
import pytest
from cellctl.drivers.camera.replay import ReplayCamera
from cellctl.tasks.base import TaskContext, task_class
from cellctl.tasks.pick import approach_blocked
from scipy.spatial import cKDTree

from cellctl.config import Config, ReplayConfig
from cellctl.vision.recognize_synth import cad_part, random_bin

T_BASE_CAMERA = np.array([[1.0, 0, 0, 0.4], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.9], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    import open3d as o3d

    from cellctl.vision.io import write_cloud

    d = tmp_path_factory.mktemp("bin")
    mesh = cad_part()
    model = d / "part.ply"
    o3d.io.write_triangle_mesh(str(model), mesh)
    sc = random_bin(mesh, 5, seed=4, spread=0.7, shape=(240, 320), fx=286.0)
    frames = d / "frames"
    frames.mkdir()
    write_cloud(frames / "000.pcd", sc.points)
    cam = ReplayCamera("cam", ReplayConfig(type="replay", path=str(frames)))
    cam.configure()
    cam.activate()
    yield cam, str(model), sc
    cam.shutdown()


def _ctx(cam, params, reports):
    return TaskContext(task_id="t1", params=params, config=Config(), camera=cam, camera_name="cam",
                       T_base_camera=T_BASE_CAMERA, report=reports.append)


def test_recognize_task_reports_instances(cell):
    cam, model, sc = cell
    Task = task_class("recognize")
    params = Task.validate_params({"model": model, "max_instances": 8}, Config())
    reports: list = []
    ctx = _ctx(cam, params, reports)
    task = Task(ctx)
    per = task.perceive(ctx)
    assert per.ok
    res = task.execute(ctx, per)
    assert res.ok and task.done(ctx)
    assert len(reports) == len(res.items) >= int((sc.visible >= 0.5).sum())
    truth_base = [T_BASE_CAMERA @ T for T in sc.poses]
    P = np.asarray(cad_part().sample_points_uniformly(3000).points)
    for it in res.items:
        T = np.asarray(it["T_base_model"])
        est = P @ T[:3, :3].T + T[:3, 3]
        # ADD-S against the nearest true instance (a part seen from its plain side may be flipped)
        add_s = min(cKDTree(P @ G[:3, :3].T + G[:3, 3]).query(est)[0].mean() for G in truth_base)
        assert add_s < 0.004


@pytest.mark.parametrize("bad", [{}, {"model": "/no/such/file.ply"}, {"model": __file__, "method": "sift"},
                                 {"model": __file__, "max_instances": 0}, {"model": __file__, "colour": 1}])
def test_recognize_params_refused(bad):
    with pytest.raises(ValueError):
        task_class("recognize").validate_params(bad, Config())


def test_pick_chooses_a_free_top_instance(cell):
    cam, model, sc = cell
    Task = task_class("pick")
    params = Task.validate_params({"model": model, "approach": 0.08}, Config())
    ctx = _ctx(cam, params, [])
    per = Task(ctx).perceive(ctx)
    assert per.ok, per.reason
    best = per.objects[0]
    T_tool = best["T_base_tool"]
    assert np.allclose(T_tool[:3, 2], [0, 0, -1], atol=1e-9)       # top-down grasp
    assert best["blocked"] <= 5 and not best["refused"]
    # the grasp is on the top of a real instance
    truth_base = [T_BASE_CAMERA @ T for T in sc.poses]
    P = np.asarray(cad_part().sample_points_uniformly(3000).points)
    T = best["T_base_model"]
    dists = [cKDTree(P @ G[:3, :3].T + G[:3, 3]).query(P @ T[:3, :3].T + T[:3, 3])[0].mean() for G in truth_base]
    k = int(np.argmin(dists))
    assert dists[k] < 0.004
    assert np.linalg.norm(T_tool[:2, 3] - truth_base[k][:2, 3]) < 0.06
    # ranks are sorted: the chosen one is the best ranked of the pickable candidates
    assert all(best["rank"] >= o["rank"] for o in per.objects)


def test_pick_refuses_without_calibration_or_robot(cell):
    cam, model, _ = cell
    Task = task_class("pick")
    params = Task.validate_params({"model": model}, Config())
    ctx = TaskContext(task_id="t2", params=params, config=Config(), camera=cam)
    per = Task(ctx).perceive(ctx)
    assert not per.ok and "calibration" in per.reason
    with pytest.raises(ValueError):
        Task.validate_params({"model": model, "T_base_place": [[1, 0, 0, 9.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                             Config())
    with pytest.raises(ValueError):
        Task.validate_params({"model": model, "T_model_grasp": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                             Config())


def test_approach_blocked_counts_points_in_the_gripper_path():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])      # tool z down
    T[:3, 3] = [0, 0, 0.1]
    above = np.array([[0.0, 0.0, 0.15], [0.01, 0.0, 0.13], [0.2, 0.0, 0.15]])
    own = np.zeros(3, dtype=bool)
    assert approach_blocked(above, own, T, 0.1, 0.03, 0.005) == 2
    own[0] = True
    assert approach_blocked(above, own, T, 0.1, 0.03, 0.005) == 1


@pytest.fixture
def arm_and_gripper():
    """The simulated PLC-fronted arm (pymodbus server) and the fake Robotiq gripper (Modbus RTU over
    socket://), both on dynamic loopback ports, through their real drivers."""
    from pathlib import Path

    from cellctl.drivers.gripper.robotiq_rtu import RobotiqGripper
    from cellctl.drivers.robot.modbus import ModbusRobot, load_register_map
    from cellctl.drivers.sim.modbus_robot import ModbusRobotServer, ModbusRobotSim
    from cellctl.drivers.sim.robotiq import RobotiqSim, TcpServer

    from cellctl.config import ModbusRobotConfig, RobotiqConfig, WorkspaceConfig

    rmap = Path(__file__).resolve().parents[2] / "config" / "examples" / "hans_plc_map.yaml"
    sim = ModbusRobotSim(load_register_map(rmap))
    srv = ModbusRobotServer(sim).start()
    ws = WorkspaceConfig(min=[-1.0, -1.0, 0.05], max=[1.0, 1.0, 1.0], tool_cone_deg=45.0)
    robot = ModbusRobot("arm", ModbusRobotConfig(type="modbus", port=srv.port, register_map=str(rmap),
                                                 poll_period=0.01, timeout=1.5), workspace=ws)
    gsim = RobotiqSim(activation_time=0.05, object_width_mm=30.0)
    gsrv = TcpServer(gsim).start()
    grip = RobotiqGripper("gripper", RobotiqConfig(type="robotiq_rtu", port=f"socket://127.0.0.1:{gsrv.port}",
                                                   poll_period=0.01))
    robot.configure()
    robot.activate()
    grip.configure()
    grip.activate()
    yield robot, grip, gsim
    robot.shutdown()
    grip.shutdown()
    srv.close()
    gsrv.close()


def test_pick_executes_and_journals_each_motion(cell, arm_and_gripper):
    cam, model, _ = cell
    robot, grip, gsim = arm_and_gripper
    Task = task_class("pick")
    params = Task.validate_params({"model": model, "approach": 0.08, "lift": 0.1, "speed": 0.5}, Config())
    journal: list = []

    def step(name, detail, fn):
        journal.append((name, "start", detail))
        out = fn()
        journal.append((name, "done", detail))
        return out

    reports: list = []
    ctx = TaskContext(task_id="p1", params=params, config=Config(), camera=cam, robot=robot, gripper=grip,
                      T_base_camera=T_BASE_CAMERA, step=step, report=reports.append)
    task = Task(ctx)
    per = task.perceive(ctx)
    res = task.execute(ctx, per)
    assert res.ok, res.reason
    assert [n for n, s, _ in journal if s == "done"] == ["open", "approach", "descend", "grip", "lift"]
    assert grip.holding() and task.done(ctx) and len(reports) == 1
    T_grasp = np.asarray(res.items[0]["T_base_tool"])
    lifted = robot.tcp_pose()
    assert np.allclose(lifted[:3, 3], T_grasp[:3, 3] + [0, 0, 0.1], atol=0.002)
    # nothing between the fingers: the task fails and says so, after lifting clear
    gsim.object_width_mm = None
    grip.open()
    task2 = Task(ctx)
    res2 = task2.execute(ctx, task2.perceive(ctx))
    assert not res2.ok and "no part" in res2.reason
    assert robot.tcp_pose()[2, 3] > T_grasp[2, 3] + 0.05


def test_recognize_task_on_an_unusable_view_fails_the_task_not_the_cell(cell, tmp_path):
    # a blocked or empty view (a few points, or all of them in one spot) is a failed task with a
    # reason (PerceptionFailed), not an internal error that would fault the cell
    from cellctl.errors import PerceptionFailed
    from cellctl.vision.io import write_cloud

    _cam, model, _sc = cell
    frames = tmp_path / "frames"
    frames.mkdir()
    write_cloud(frames / "000.pcd", np.full((50, 3), [0.1, 0.0, 0.8]) + 1e-6 * np.arange(150).reshape(50, 3))
    cam = ReplayCamera("cam", ReplayConfig(type="replay", path=str(frames)))
    cam.configure()
    cam.activate()
    try:
        Task = task_class("recognize")
        ctx = _ctx(cam, Task.validate_params({"model": model}, Config()), [])
        with pytest.raises(PerceptionFailed, match="scene unusable"):
            Task(ctx).perceive(ctx)
    finally:
        cam.shutdown()
