"""Hand-eye calibration in the simulated cell, over the real protocols: plan poses, move the fake
UR10 through them (ur_rtde) while the fake ToF camera (Aravis) images a ChArUco board carried by
the tool, solve eye-to-hand, check the result against the camera's true mount, verify online on
new poses, and hand the stored result to the config the daemon loads."""
import contextlib
import json
import subprocess
import sys
import time

import numpy as np
import yaml

from cellctl.config import dump_config, load_config
from cellctl.geometry import rotation_angle
from cellctl.procs import child_env

HOST = "127.0.0.8"
BOARD = {"type": "charuco", "squares_x": 7, "squares_y": 5, "square_length": 0.04, "marker_length": 0.03,
         "dictionary": "DICT_5X5_100"}
T_TOOL_BOARD = [[1, 0, 0, -0.14], [0, 1, 0, -0.10], [0, 0, 1, 0.005], [0, 0, 0, 1]]


@contextlib.contextmanager
def running_sim(cell_yaml):
    """`cellctl sim --config CELL` (fake UR controller + fake ToF camera) while the block runs."""
    sim = subprocess.Popen([sys.executable, "-m", "cellctl", "sim", "--config", str(cell_yaml)], env=child_env(),
                           stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        for line in sim.stdout:
            if line.startswith("simulated cell running"):
                break
        else:
            raise AssertionError("simulated cell did not start")
        yield sim
    finally:
        sim.terminate()
        sim.wait(30)


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "cellctl", *args], capture_output=True, text=True, timeout=timeout)


def test_eye_to_hand_calibration_in_the_simulated_cell(tmp_path):
    from tests_e2e_helpers import ensure_free_ur_host
    ensure_free_ur_host(HOST)
    cfg = load_config(None, [f"sim.ur.host={HOST}", f"robot.host={HOST}", f"sim.camera.host={HOST}",
                             f"cameras.overhead.address={HOST}", "sim.world.boxes.layers=0",
                             f"sim.world.board={json.dumps({'T_tool_board': T_TOOL_BOARD})}"])
    truth = np.asarray(cfg.sim.camera.T_base_camera)
    cell_yaml = tmp_path / "cell.yaml"
    cell_yaml.write_text(dump_config(cfg))
    board = tmp_path / "board.yaml"
    board.write_text(yaml.safe_dump(BOARD))
    with running_sim(cell_yaml):
        # the planner needs only rough guesses of the camera and board mounts
        guess_cam = json.dumps((truth + np.array(
            [[0, 0, 0, 0.03], [0, 0, 0, -0.02], [0, 0, 0, 0.05], [0, 0, 0, 0]])).tolist())
        for name, seed, count in (("poses", 0, 8), ("verify_poses", 7, 4)):
            p = cli("calibrate", "plan", "--mode", "eye-to-hand", "--config", str(cell_yaml), "--count", str(count),
                    "--board", str(board), "--camera-pose", guess_cam, "--board-mount=-0.13,-0.09,0.0,0,0,0",
                    "--distance", "0.85", "1.0", "--seed", str(seed), "--output", str(tmp_path / f"{name}.json"))
            assert p.returncode == 0, p.stderr
        t0 = time.monotonic()
        p = cli("calibrate", "collect", "--config", str(cell_yaml), "--poses", str(tmp_path / "poses.json"),
                "--board", str(board), "--out", str(tmp_path / "ds"), "--speed", "0.5")
        assert p.returncode == 0, p.stderr
        assert len(list((tmp_path / "ds" / "samples").iterdir())) == 8
        collect_s = time.monotonic() - t0
        p = cli("calibrate", "handeye", "--dataset", str(tmp_path / "ds"), "--mode", "eye-to-hand", "--json",
                "--output", str(tmp_path / "cal.yaml"), "--camera-serial", cfg.cameras["overhead"].serial)
        assert p.returncode == 0, p.stderr
        res = json.loads(p.stdout)
        T = np.asarray(res["T_base_camera"])
        dt_mm = float(np.linalg.norm(T[:3, 3] - truth[:3, 3]) * 1000)
        dr_deg = float(np.degrees(rotation_angle(T[:3, :3], truth[:3, :3])))
        print(f"sim eye-to-hand: {dt_mm:.2f} mm, {dr_deg:.3f} deg from the true mount; collect {collect_s:.0f} s")
        assert dt_mm < 2.0 and dr_deg < 0.2
        assert res["samples_used"] >= 6
        # online verification on poses the solver never saw
        p = cli("calibrate", "verify", "--calibration", str(tmp_path / "cal.yaml"), "--config", str(cell_yaml),
                "--poses", str(tmp_path / "verify_poses.json"), "--board", str(board), "--json")
        assert p.returncode == 0, p.stdout + p.stderr
    # the stored result is what a cell config names; the daemon's check accepts it for this camera
    cell2 = tmp_path / "cell2.yaml"
    doc = yaml.safe_load(cell_yaml.read_text())
    doc["calibration"] = [{"camera": "overhead", "mode": "eye-to-hand", "file": "cal.yaml"}]
    cell2.write_text(yaml.safe_dump(doc))
    p = cli("check-config", str(cell2))
    assert p.returncode == 0, p.stderr
    from cellctl.calibration.store import load_calibration
    assert load_calibration(tmp_path / "cal.yaml").is_valid_for(cfg.cameras["overhead"].serial, mode="eye-to-hand")


def test_eye_in_hand_calibration_in_the_simulated_cell(tmp_path):
    """Camera on the tool, board lying on the pallet: T_tool_camera recovered over the real protocols."""
    from tests_e2e_helpers import ensure_free_ur_host
    host = "127.0.0.9"
    ensure_free_ur_host(host)
    T_base_board = [[1, 0, 0, 0.61], [0, -1, 0, 0.10], [0, 0, -1, -0.352], [0, 0, 0, 1]]   # printed side up
    T_tool_camera = [[1, 0, 0, 0.0], [0, 1, 0, 0.06], [0, 0, 1, 0.0], [0, 0, 0, 1]]
    cfg = load_config(None, [f"sim.ur.host={host}", f"robot.host={host}", f"sim.camera.host={host}",
                             f"cameras.overhead.address={host}", "sim.world.boxes.layers=0",
                             f"sim.world.board={json.dumps({'T_base_board': T_base_board})}",
                             f"sim.camera.T_tool_camera={json.dumps(T_tool_camera)}"])
    cell_yaml = tmp_path / "cell.yaml"
    cell_yaml.write_text(dump_config(cfg))
    board = tmp_path / "board.yaml"
    board.write_text(yaml.safe_dump(BOARD))
    with running_sim(cell_yaml):
        # rough guesses: board about 1 cm off, camera mount 1 cm off
        p = cli("calibrate", "plan", "--mode", "eye-in-hand", "--config", str(cell_yaml), "--count", "8",
                "--board", str(board), "--board-pose", json.dumps([[1, 0, 0, 0.62], [0, -1, 0, 0.09],
                                                                   [0, 0, -1, -0.35], [0, 0, 0, 1]]),
                "--camera-mount", "0,0.05,0,0,0,0", "--distance", "0.4", "0.55",
                "--output", str(tmp_path / "poses.json"))
        assert p.returncode == 0, p.stderr
        p = cli("calibrate", "collect", "--config", str(cell_yaml), "--poses", str(tmp_path / "poses.json"),
                "--board", str(board), "--out", str(tmp_path / "ds"), "--speed", "0.5")
        assert p.returncode == 0, p.stderr
        p = cli("calibrate", "handeye", "--dataset", str(tmp_path / "ds"), "--mode", "eye-in-hand", "--json")
        assert p.returncode == 0, p.stderr
        res = json.loads(p.stdout)
    T, truth = np.asarray(res["T_tool_camera"]), np.asarray(T_tool_camera, dtype=float)
    dt_mm = float(np.linalg.norm(T[:3, 3] - truth[:3, 3]) * 1000)
    dr_deg = float(np.degrees(rotation_angle(T[:3, :3], truth[:3, :3])))
    print(f"sim eye-in-hand: {dt_mm:.2f} mm, {dr_deg:.3f} deg from the true mount")
    assert dt_mm < 2.0 and dr_deg < 0.2
    Tb = np.asarray(res["T_base_target"])
    assert np.linalg.norm(Tb[:3, 3] - np.asarray(T_base_board)[:3, 3]) < 0.003
