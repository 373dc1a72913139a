"""Dataset checks of `cellctl calibrate handeye`: board dictionary given by OpenCV id, intrinsics of
the wrong image size, broken sample folders, and results that no calibration of this mode explains."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import yaml

from cellctl.calibration.targets import Detector, load_board

REPO = Path(__file__).resolve().parents[2]


def _cli(*args):
    p = subprocess.run([sys.executable, "-m", "cellctl", "calibrate", *args], capture_output=True, text=True,
                       timeout=300, cwd=REPO)
    return p.returncode, p.stdout, p.stderr


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_board_dictionary_as_opencv_id(eih_dataset, tmp_path):
    d, _ = eih_dataset
    board = yaml.safe_load((d / "board.yaml").read_text())
    name = board["dictionary"]
    (tmp_path / "board.yaml").write_text(yaml.safe_dump({**board, "dictionary": int(getattr(cv2.aruco, name))}))
    spec = load_board(tmp_path / "board.yaml")
    assert spec.dictionary == name
    img = cv2.imread(str(d / "samples" / "s00" / "image.png"), cv2.IMREAD_UNCHANGED)
    assert Detector(spec).detect(img).count >= 6
    # an unknown id is bad input, named as such (exit 2, nothing on stdout)
    bad = _copy(d, tmp_path / "bad")
    (bad / "board.yaml").write_text(yaml.safe_dump({**board, "dictionary": 99}))
    rc, stdout, err = _cli("handeye", "--dataset", str(bad), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == "" and "unknown ArUco dictionary id 99" in err


def test_intrinsics_of_another_image_size_are_bad_input(eih_dataset, tmp_path):
    d, _ = eih_dataset
    bad = _copy(d, tmp_path / "half")
    intr = json.loads((d / "intrinsics.json").read_text())
    half = {**intr, "width": intr["width"] // 2, "height": intr["height"] // 2,
            **{k: intr[k] / 2 for k in ("fx", "fy", "cx", "cy")}}
    (bad / "intrinsics.json").write_text(json.dumps(half))
    rc, stdout, err = _cli("handeye", "--dataset", str(bad), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == ""
    assert f"intrinsics are for {half['width']}x{half['height']}" in err and f"{intr['width']}x{intr['height']}" in err


def test_broken_sample_folder_is_rejected_not_fatal(eih_dataset, tmp_path):
    d, truth = eih_dataset
    ds = _copy(d, tmp_path / "broken")
    (ds / "samples" / "s03" / "pose.json").unlink()
    (ds / "samples" / "s05" / "pose.json").write_text("{not json")
    (ds / "samples" / "s07" / "image.png").write_bytes(b"not a png")
    rc, stdout, err = _cli("handeye", "--dataset", str(ds), "--mode", "eye-in-hand", "--json")
    assert rc == 0, err
    obj = json.loads(stdout)
    assert obj["samples_used"] == 9
    reasons = {r["sample"]: " ".join(r["reasons"]) for r in obj["samples_rejected"]}
    assert "pose.json missing" in reasons["s03"] and "not valid JSON" in reasons["s05"]
    assert "cannot read image" in reasons["s07"]
    # a malformed dataset (no board.yaml) stays bad input
    (ds / "board.yaml").unlink()
    rc, stdout, err = _cli("handeye", "--dataset", str(ds), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == "" and "board.yaml" in err


def test_wrong_mode_is_no_credible_result_and_names_the_right_one(eih_dataset):
    d, _ = eih_dataset
    rc, stdout, err = _cli("handeye", "--dataset", str(d), "--mode", "eye-to-hand", "--json")
    assert rc == 3, err
    assert "no credible eye-to-hand result" in err and "fit --mode eye-in-hand well" in err
    assert set(json.loads(stdout)) == {"error"}
    # the limits are the operator's: wide enough, the same solve is accepted
    rc, stdout, err = _cli("handeye", "--dataset", str(d), "--mode", "eye-to-hand", "--json",
                           "--max-residual-deg", "180", "--max-residual-mm", "1e6", "--max-residual-px-ratio", "1e6")
    assert rc == 0, err
    obj = json.loads(stdout)
    assert obj["residuals"]["rotation_deg_rms"] > 2.0 and obj["credibility"]["max_residual_deg"] == 180


def test_verify_checks_image_size_and_skips_broken_samples(eih_dataset, tmp_path):
    from cellctl.calibration.store import CalibrationResult, save_calibration
    d, truth = eih_dataset
    cal = tmp_path / "cal.yaml"
    save_calibration(CalibrationResult("eye-in-hand", truth.X, truth.Y, method="truth", samples_used=12,
                                       intrinsics=json.loads((d / "intrinsics.json").read_text())), cal)
    ds = _copy(d, tmp_path / "new")
    (ds / "samples" / "s02" / "pose.json").unlink()
    rc, stdout, err = _cli("verify", "--calibration", str(cal), "--dataset", str(ds), "--json")
    assert rc == 0, err
    out = json.loads(stdout)
    assert out["samples_checked"] == 11 and {"sample": "s02", "reason": "pose.json missing"} in out["skipped"]
    intr = json.loads((d / "intrinsics.json").read_text())
    (ds / "intrinsics.json").write_text(json.dumps({**intr, "width": 2 * intr["width"], "height": 2 * intr["height"]}))
    rc, stdout, err = _cli("verify", "--calibration", str(cal), "--dataset", str(ds), "--json")
    assert rc == 2 and stdout == "" and "intrinsics are for" in err


def test_lengths_in_millimetres_are_bad_input_naming_the_units(eih_dataset, tmp_path):
    d, _ = eih_dataset
    board = yaml.safe_load((d / "board.yaml").read_text())
    mm = _copy(d, tmp_path / "board_mm")
    (mm / "board.yaml").write_text(yaml.safe_dump({**board, "square_length": 1000 * board["square_length"],
                                                   "marker_length": 1000 * board["marker_length"]}))
    rc, stdout, err = _cli("handeye", "--dataset", str(mm), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == "" and "not in metres" in err, err
    poses = _copy(d, tmp_path / "poses_mm")
    for p in (poses / "samples").glob("*/pose.json"):
        T = json.loads(p.read_text())["T_base_tool"]
        for r in range(3):
            T[r][3] *= 1000
        p.write_text(json.dumps({"T_base_tool": T}))
    rc, stdout, err = _cli("handeye", "--dataset", str(poses), "--mode", "eye-in-hand", "--json")
    assert rc == 2 and stdout == "" and "not in metres" in err, err
