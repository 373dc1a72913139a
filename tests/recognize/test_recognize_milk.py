"""Recognition on the real PCL tabletop scene: the milk carton (ground truth identity), also in
randomly transformed copies of the scene, through the API and the `cellctl recognize` contract."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
from conftest import REPO, pose_error, shared_file
from scipy.spatial.transform import Rotation

from cellctl.vision import recognize as rec


def test_milk_found_at_identity(milk, milk_model):
    _, scene = milk
    found = rec.recognize(milk_model, scene.points, viewpoint=(0.0, 0.0, 0.0))
    assert found, "milk carton not found"
    rot, dist = pose_error(found[0].T_scene_model, np.eye(4), milk_model.centre)
    assert rot < 1.0 and dist < 0.005, (rot, dist)
    assert found[0].score > 0.6
    # the carton is in the scene once: any further instance would be a false positive
    assert len(found) == 1, [(i.score, pose_error(i.T_scene_model, np.eye(4), milk_model.centre)) for i in found]


def test_milk_in_transformed_scene(milk, milk_model):
    """A random rigid transform of the whole (organized) scene: the pose follows it; the camera
    centre is recovered from the pixel grid."""
    _, scene = milk
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [35, -60, 140], degrees=True).as_matrix()
    T[:3, 3] = [0.4, -1.2, 2.5]
    pts = scene.points @ T[:3, :3].T + T[:3, 3]
    vp = rec.estimate_viewpoint(pts, scene.grid_index, scene.organized_shape)
    assert vp is not None and np.linalg.norm(vp - T[:3, 3]) < 0.01
    found = rec.recognize(milk_model, pts, viewpoint=vp)
    assert len(found) == 1
    rot, dist = pose_error(found[0].T_scene_model, T, milk_model.centre)
    assert rot < 1.0 and dist < 0.005, (rot, dist)


def test_cli_contract_on_transformed_model(tmp_path, milk):
    """`cellctl recognize --json`: transform the model file instead; T_scene_model = inverse."""
    from cellctl.vision.io import write_cloud

    model, _ = milk
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    T[:3, 3] = [0.05, 0.3, -0.2]
    mp = tmp_path / "milk_moved.pcd"
    write_cloud(mp, model.points @ T[:3, :3].T + T[:3, 3])
    r = subprocess.run([sys.executable, "-m", "cellctl", "recognize", "--model", str(mp), "--scene",
                        str(shared_file("pcl/milk_cartoon_all_small_clorox.pcd")), "--json", "--max-instances", "3"],
                       capture_output=True, text=True, cwd=REPO, timeout=300, check=False,
                       env={**os.environ, "CELLCTL_CACHE_DIR": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"instances", "time_ms"} and out["time_ms"] > 0
    assert 1 <= len(out["instances"]) <= 3
    best = out["instances"][0]
    assert {"T_scene_model", "score", "fitness"} <= set(best)
    T_expect = np.linalg.inv(T)
    centre = (model.points @ T[:3, :3].T + T[:3, 3]).mean(0)
    rot, dist = pose_error(best["T_scene_model"], T_expect, centre)
    assert rot < 1.0 and dist < 0.005, (rot, dist)


def test_cli_bad_input_exit_2(tmp_path, capsys):
    from cellctl.cli import main

    bad = tmp_path / "empty.pcd"
    bad.write_text("")
    assert main(["recognize", "--model", str(bad), "--scene", str(bad), "--json"]) == 2
    assert "error" in json.loads(capsys.readouterr().out)
    assert main(["recognize", "--model", str(bad), "--scene", str(bad), "--json", "--max-instances", "0"]) == 2
    assert main(["recognize", "--model", str(bad), "--scene", str(bad), "--method", "sift"]) == 2


def test_cli_prepared_model_cache(tmp_path, monkeypatch, capsys, milk):
    """The prepared model (with its PPF table) is cached by the model file's hash: the second run
    reads it and reports the same instances; a damaged cache entry is prepared again."""
    from cellctl.cli import main

    monkeypatch.setenv("CELLCTL_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["recognize", "--model", str(shared_file("pcl/milk.pcd")),
            "--scene", str(shared_file("pcl/milk_cartoon_all_small_clorox.pcd")), "--json"]
    assert main(argv) == 0
    first = json.loads(capsys.readouterr().out)["instances"]
    files = list((tmp_path / "cache").glob("recognize-*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["instances"] == first
    assert files[0].stat().st_mtime_ns == stamp, "cache hit must not rewrite the entry"
    files[0].write_bytes(b"not a model")
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["instances"] == first
    assert main(argv + ["--no-cache"]) == 0
    assert json.loads(capsys.readouterr().out)["instances"] == first
