"""`cellctl detect-boxes` end to end: files in, exactly one JSON object out, exit codes."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import REPO, cli


def cli_process(*args):
    """The command in a fresh Python process."""
    p = subprocess.run([sys.executable, "-m", "cellctl", "detect-boxes", *map(str, args)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def scene_files(synth, tmp_path_factory):
    d = tmp_path_factory.mktemp("boxes")
    sc = synth.make_scene(np.random.default_rng(11), kind="touching", size=(0.35, 0.25, 0.18))
    cv2.imwrite(str(d / "depth.png"), np.clip(np.rint(sc.depth * 1000), 0, 65535).astype(np.uint16))
    (d / "intr.json").write_text(json.dumps(sc.intr.to_json()))
    (d / "extr.json").write_text(json.dumps({"T_base_camera": sc.T_base_camera.tolist()}))
    (d / "cam2root.json").write_text(json.dumps({"cam2root": sc.T_base_camera.tolist()}))
    return d, sc


def test_json_contract_in_base_frame(scene_files):
    d, sc = scene_files
    rc, out, err = cli_process("--depth", d / "depth.png", "--intrinsics", d / "intr.json", "--box-size", 0.35, 0.25,
                               0.18, "--cam-to-base", d / "extr.json", "--json")
    assert rc == 0, err
    doc = json.loads(out)
    assert set(doc) == {"boxes", "time_ms"} and doc["time_ms"] > 0
    required = [b for b in sc.boxes if b.requested and b.visible >= 0.6]
    assert len(doc["boxes"]) == len(required)
    for b in doc["boxes"]:
        assert set(b) == {"T", "size", "score"}
        T = np.array(b["T"])
        assert T.shape == (4, 4) and b["size"] == [0.35, 0.25, 0.18] and 0 <= b["score"] <= 1
        e = min(np.linalg.norm(T[:3, 3] - g.T[:3, 3]) for g in required)
        assert e < 0.01
        assert T[2, 2] > 0.99          # z up in the base frame
    # the cam2root layout of the real data is accepted and gives the same answer
    rc2, out2, _ = cli("--depth", d / "depth.png", "--intrinsics", d / "intr.json", "--box-size", 0.35, 0.25, 0.18,
                       "--cam-to-base", d / "cam2root.json", "--json")
    assert rc2 == 0
    assert [b["T"] for b in json.loads(out2)["boxes"]] == [b["T"] for b in doc["boxes"]]


def test_camera_frame_and_no_box(scene_files):
    d, sc = scene_files
    rc, out, _ = cli("--depth", d / "depth.png", "--intrinsics", d / "intr.json", "--box-size", 0.35, 0.25, 0.18, "--json")
    assert rc == 0
    boxes = json.loads(out)["boxes"]
    assert boxes and all(np.array(b["T"])[2, 3] > 0.5 for b in boxes)    # in front of the camera
    # a size that is not on the pallet: exit 0 with an empty list
    rc, out, _ = cli("--depth", d / "depth.png", "--intrinsics", d / "intr.json", "--box-size", 0.9, 0.7, 0.5, "--json")
    assert rc == 0 and json.loads(out)["boxes"] == []


def test_cloud_input(scene_files):
    d, sc = scene_files
    from cellctl.frame import depth_to_points
    from cellctl.vision.io import write_cloud

    P = depth_to_points(sc.depth, sc.intr)
    write_cloud(d / "scene.ply", P)
    rc, out, err = cli("--cloud", d / "scene.ply", "--box-size", 0.35, 0.25, 0.18, "--cam-to-base", d / "extr.json", "--json")
    assert rc == 0, err
    boxes = json.loads(out)["boxes"]
    assert len(boxes) >= 8
    for b in boxes:
        T = np.array(b["T"])
        assert min(np.linalg.norm(T[:3, 3] - g.T[:3, 3]) for g in sc.boxes) < 0.01


@pytest.mark.parametrize("case", ["missing", "not_png", "size_order", "size_zero", "intr_mismatch", "intr_bad", "intr_nan", "extr_bad"])
def test_bad_input_exit_2(scene_files, case, tmp_path):
    d, _ = scene_files
    depth, intr, size = d / "depth.png", d / "intr.json", ["0.35", "0.25", "0.18"]
    extra = []
    if case == "missing":
        depth = tmp_path / "nope.png"
    elif case == "not_png":
        depth = tmp_path / "x.png"
        depth.write_text("not an image")
    elif case == "size_order":
        size = ["0.25", "0.35", "0.18"]
    elif case == "size_zero":
        size = ["0.35", "0.25", "0"]
    elif case == "intr_mismatch":
        intr = tmp_path / "i.json"
        intr.write_text(json.dumps({"width": 320, "height": 240, "fx": 500, "fy": 500, "cx": 160, "cy": 120}))
    elif case == "intr_bad":
        intr = tmp_path / "i.json"
        intr.write_text('{"width": 640')
    elif case == "intr_nan":
        # json.dumps writes NaN, as the outside audit's file had it: refused, not "no boxes"
        intr = tmp_path / "i.json"
        intr.write_text(json.dumps({**json.loads((d / "intr.json").read_text()), "fx": float("nan")}))
    elif case == "extr_bad":
        e = tmp_path / "e.json"
        e.write_text(json.dumps({"T_base_camera": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}))
        extra = ["--cam-to-base", e]
    rc, out, err = cli("--depth", depth, "--intrinsics", intr, "--box-size", *size, *extra, "--json")
    assert rc == 2
    assert out == ""
    assert err.strip()
