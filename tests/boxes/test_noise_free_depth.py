"""A noise-free, exactly level depth image (a simulated camera, a replayed render) is valid input."""
import json

import cv2
import numpy as np

from conftest import cli


def test_exact_floor_and_box_top(tmp_path):
    # floor at 2.000 m and one 0.40 x 0.30 x 0.25 m box whose top is at 1.750 m, no noise at all:
    # every floor pixel has the same depth, which once put the support check's floor level on a
    # histogram bin edge and ended in an internal error
    W, H, f = 160, 120, 140.0
    z = np.full((H, W), 2000, np.uint16)
    hw, hh = int(0.2 * f / 1.75), int(0.15 * f / 1.75)
    z[60 - hh:60 + hh, 80 - hw:80 + hw] = 1750
    cv2.imwrite(str(tmp_path / "depth.png"), z)
    (tmp_path / "intr.json").write_text(json.dumps({"width": W, "height": H, "fx": f, "fy": f,
                                                     "cx": 79.5, "cy": 59.5}))
    rc, out, err = cli("--depth", tmp_path / "depth.png", "--intrinsics", tmp_path / "intr.json",
                       "--box-size", 0.4, 0.3, 0.25, "--json")
    assert rc == 0, err
    boxes = json.loads(out)["boxes"]
    assert len(boxes) == 1
    T = np.array(boxes[0]["T"])
    assert np.linalg.norm(T[:3, 3] - [0.0, 0.0, 1.875]) < 0.01     # centre 0.125 m under the top


def test_exact_floor_with_camera_to_base(tmp_path):
    # the same kind of image with the camera pose given: the floor height found in the base frame
    # (the support check's lift of each box above it) came from the same empty selection
    W, H, f = 160, 120, 140.0
    z = np.full((H, W), 2000, np.uint16)                  # a table 0.5 m high
    hw, hh = int(0.2 * f / 1.75), int(0.15 * f / 1.75)
    z[60 - hh:60 + hh, 80 - hw:80 + hw] = 1750
    cv2.imwrite(str(tmp_path / "depth.png"), z)
    (tmp_path / "intr.json").write_text(json.dumps({"width": W, "height": H, "fx": f, "fy": f,
                                                     "cx": 79.5, "cy": 59.5}))
    T = [[1, 0, 0, 0.1], [0, -1, 0, 0.2], [0, 0, -1, 2.5], [0, 0, 0, 1]]     # 2.5 m above the base
    (tmp_path / "extr.json").write_text(json.dumps({"T_base_camera": T}))
    rc, out, err = cli("--depth", tmp_path / "depth.png", "--intrinsics", tmp_path / "intr.json",
                       "--box-size", 0.4, 0.3, 0.25, "--cam-to-base", tmp_path / "extr.json", "--json")
    assert rc == 0, err
    boxes = json.loads(out)["boxes"]
    assert len(boxes) == 1
    T = np.array(boxes[0]["T"])
    assert np.linalg.norm(T[:3, 3] - [0.1, 0.2, 0.625]) < 0.01     # on the table, centre 0.125 m up
    assert T[2, 2] > 0.99
