"""CLI contract and exit codes, the result store, planning, the board renderer, and the real Franka set."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellctl.calibration.plan import PlanLimits, plan_poses, rotation_diversity
from cellctl.calibration.store import CalibrationFileError, CalibrationResult, load_calibration, save_calibration
from cellctl.calibration.synthetic import transform_error
from cellctl.calibration.targets import BoardSpec, Detector, board_pose
from cellctl.drivers.sim.board import render_board_intensity
from cellctl.geometry import make_T

from conftest import SMALL_INTR

REPO = Path(__file__).resolve().parents[2]
FRANKA = REPO.parent / "shared" / "data" / "handeye-franka-charuco"


def _cli(*args):
    p = subprocess.run([sys.executable, "-m", "cellctl", "calibrate", *args], capture_output=True, text=True,
                       timeout=300, cwd=REPO)
    return p.returncode, p.stdout, p.stderr


def test_cli_handeye_contract(eih_dataset, tmp_path):
    d, truth = eih_dataset
    out = tmp_path / "cal.yaml"
    rc, stdout, _err = _cli("handeye", "--dataset", str(d), "--mode", "eye-in-hand", "--json", "--output", str(out),
                            "--camera-serial", "CAM1")
    assert rc == 0
    obj = json.loads(stdout)                       # exactly one JSON object on stdout
    T = np.asarray(obj["T_tool_camera"])
    assert T.shape == (4, 4) and np.asarray(obj["T_base_target"]).shape == (4, 4)
    assert transform_error(T, truth.X)[1] < 0.6
    assert {"rotation_deg_rms", "translation_mm_rms"} <= set(obj["residuals"]) and obj["samples_used"] == 12
    assert "tsai" in obj["per_method"] and obj["uncertainty"]["translation_mm"]
    assert obj["warnings"] == []                   # 0.014 deg / 0.17 mm: well determined
    cal = load_calibration(out)
    assert cal.mode == "eye-in-hand" and np.allclose(cal.T, T) and cal.is_valid_for("CAM1")
    assert not cal.is_valid_for("OTHER")
    # offline verification of the stored calibration against the same poses
    rc, stdout, _ = _cli("verify", "--calibration", str(out), "--dataset", str(d), "--json")
    assert rc == 0 and json.loads(stdout)["translation_mm_rms"] < 2.0


def test_cli_warns_when_the_result_is_not_pinned_down(eih_dataset):
    """Robot poses good only to 2 mm / 0.2 deg: the 1-sigma uncertainty (about 0.2 deg / 2.6 mm)
    exceeds what a pick needs; the result is still given, with a warning on stderr and in the JSON."""
    d, _ = eih_dataset
    rc, stdout, err = _cli("handeye", "--dataset", str(d), "--mode", "eye-in-hand", "--json",
                           "--robot-sigma-mm", "2", "--robot-sigma-deg", "0.2")
    assert rc == 0
    obj = json.loads(stdout)
    assert len(obj["warnings"]) == 1 and "exceeds 0.05 deg / 0.5 mm" in obj["warnings"][0]
    assert "exceeds" in err and obj["uncertainty"]["translation_mm_total"] > 0.5


def test_cli_exit_codes(tmp_path, eih_dataset):
    rc, stdout, err = _cli("handeye", "--dataset", str(tmp_path / "missing"), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == "" and "not found" in err
    d, _ = eih_dataset
    rc, _, _ = _cli("handeye", "--dataset", str(d), "--mode", "sideways", "--json")
    assert rc == 2
    # two samples only: no credible result -> 3
    small = tmp_path / "small"
    (small / "samples").mkdir(parents=True)
    (small / "board.yaml").write_text((d / "board.yaml").read_text())
    (small / "intrinsics.json").write_text((d / "intrinsics.json").read_text())
    for name in ("s00", "s01"):
        (small / "samples" / name).mkdir()
        for f in ("image.png", "pose.json"):
            (small / "samples" / name / f).write_bytes((d / "samples" / name / f).read_bytes())
    rc, stdout, _ = _cli("handeye", "--dataset", str(small), "--mode", "eye-in-hand", "--json")
    assert rc == 3 and "error" in json.loads(stdout)
    (small / "board.yaml").write_text("type: charuco\nsquares_x: 5\n")
    rc, _, err = _cli("handeye", "--dataset", str(small), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and "square" in err


def test_store_rejects_bad_files(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mode: eye-to-hand\nT_base_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,0]]\n")
    with pytest.raises(CalibrationFileError, match="4x4"):
        load_calibration(p)
    with pytest.raises(CalibrationFileError, match="not found"):
        load_calibration(tmp_path / "none.yaml")
    r = CalibrationResult("eye-to-hand", make_T(t=[0.1, 0.2, 1.0]), samples_used=15, camera_serial="SIMBLAZE01")
    save_calibration(r, p)
    back = load_calibration(p)
    assert back.is_valid_for("SIMBLAZE01", mode="eye-to-hand") and not back.is_valid_for(mode="eye-in-hand")
    assert np.allclose(back.T, r.T)


def test_plan_poses_stay_in_workspace_with_varied_axes():
    lim = PlanLimits(min=(-1.0, -1.0, 0.0), max=(1.0, 1.0, 1.0), cone_axis=(0, 0, -1), cone_deg=60)
    T_base_target = make_T(cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0], [0.5, -0.1, 0.0])
    T_tool_camera = make_T(t=[0.0, 0.05, 0.05])
    poses = plan_poses(12, "eye-in-hand", T_base_target=T_base_target, T_tool_camera=T_tool_camera, limits=lim,
                       board_center=np.array([0.18, 0.12, 0.0]))
    assert len(poses) == 12 and all(lim.allows(T) for T in poses)
    d = rotation_diversity(poses)
    assert min(d["axis_spread_deg"]) > 3.0 and d["max_relative_rotation_deg"] > 30


def test_rendered_board_gives_true_pose():
    spec = BoardSpec("charuco", 7, 5, 0.04, 0.03, "DICT_5X5_100")
    T_cam_board = make_T(cv2.Rodrigues(np.array([0.3, -0.35, 0.2]))[0], [-0.12, -0.08, 0.62])
    img, mask = render_board_intensity(spec.to_dict(), T_cam_board, np.eye(4), SMALL_INTR)
    assert img.dtype == np.uint8 and mask.any()
    det = Detector(spec).detect(img)
    assert det is not None and det.count == 24
    T, rms = board_pose(det, SMALL_INTR)
    rot, tr = transform_error(T, T_cam_board)
    assert rms < 0.3 and rot < 0.3 and tr < 1.0, (rms, rot, tr)


@pytest.mark.skipif(not FRANKA.exists(), reason=f"real data not present: {FRANKA} (../shared/data relative to the repo)")
def test_franka_real_data_close_to_author():
    rc, stdout, _err = _cli("handeye", "--dataset", str(FRANKA), "--mode", "eye-in-hand", "--json")
    assert rc == 0
    obj = json.loads(stdout)
    ref = obj["reference"]
    # the author's Daniilidis result is a reference (its own consistency error is 2.8 +- 2.0 mm)
    assert ref["translation_mm"] < 8.0 and ref["rotation_deg"] < 1.0, ref
    assert obj["samples_used"] >= 10
    A = np.asarray(ref["T_tool_camera"])
    dan = np.asarray(obj["per_method"]["daniilidis"]["T_tool_camera"])
    assert transform_error(dan, A)[1] < 2.0        # the same solver on the same data reproduces the author's


def test_cli_plan(tmp_path):
    out = tmp_path / "poses.json"
    rc, stdout, _ = _cli("plan", "--mode", "eye-to-hand", "--count", "8", "--json", "--output", str(out),
                         "--camera-pose", "[[0,-1,0,0.75],[-1,0,0,0],[0,0,-1,1.6],[0,0,0,1]]",
                         "--board-mount=-0.175,-0.125,0.03,0,0,0", "--distance", "0.6", "0.9")
    assert rc == 0
    obj = json.loads(stdout)
    assert len(obj["poses"]) == 8 and json.loads(out.read_text())["poses"] == obj["poses"]
    lim = PlanLimits(min=(-1.3, -1.3, -0.45), max=(1.3, 1.3, 1.2), cone_deg=45.0)   # the embedded sim.yaml
    assert all(lim.allows(np.asarray(T)) for T in obj["poses"])
    rc, _, err = _cli("plan", "--mode", "eye-in-hand", "--count", "8")
    assert rc == 2 and "needs" in err
