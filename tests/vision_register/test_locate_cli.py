"""`cellctl locate` contract: JSON pose on real scans and synthetic CAD scans, exit codes 2 and 3."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest
from conftest import DATA, REPO, T_BUN0_BUN4, pose_error, random_T

from cellctl.cli import main
from cellctl.vision import io
from cellctl.vision import models as Mo


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CELLCTL_CACHE_DIR", str(tmp_path / "cache"))


def _run(capsys, *argv):
    rc = main(["locate", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_bunny_scan_to_scan_as_a_subprocess(tmp_path):
    env = dict(os.environ, CELLCTL_CACHE_DIR=str(tmp_path / "c"))
    p = subprocess.run([sys.executable, "-m", "cellctl", "locate", "--model", str(DATA / "bun4.pcd"),
                        "--scene", str(DATA / "bun0.pcd"), "--json"], capture_output=True, text=True,
                       cwd=REPO, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)                       # exactly one JSON object on stdout
    assert set(out) == {"T_scene_model", "fitness", "rmse", "time_ms"}
    ang, dist = pose_error(np.array(out["T_scene_model"]), T_BUN0_BUN4)
    assert ang < 2.0 and dist < 0.0025               # 1% of the bunny's diameter
    assert "units" in p.stderr


def test_milk_in_cluttered_scene_after_random_transform(shared_pcl, tmp_path, capsys):
    scene = io.read_cloud(shared_pcl / "milk_cartoon_all_small_clorox.pcd")
    T = random_T(11, 0.4)
    io.write_cloud(tmp_path / "scene.pcd", scene.points @ T[:3, :3].T + T[:3, 3])
    rc, out, err = _run(capsys, "--model", DATA / "milk.pcd", "--scene", tmp_path / "scene.pcd", "--json")
    assert rc == 0, err
    res = json.loads(out)
    ang, dist = pose_error(np.array(res["T_scene_model"]), T)     # truth: identity before T
    assert ang < 1.0 and dist < 0.003
    assert res["fitness"] > 0.8


def test_pin_shaft_mesh_in_mm_located_in_a_synthetic_mm_scan(tmp_path, capsys):
    mesh = Mo.pin_shaft()
    tpl = Mo.template_from_mesh(mesh)
    sc = Mo.synthetic_scene(mesh, seed=4, template=tpl, noise_sigma=0.001, outlier_fraction=0.01)
    mm = o3d.geometry.TriangleMesh(mesh).scale(1000.0, center=(0, 0, 0))
    mm.compute_vertex_normals()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "pin.stl"), mm)
    io.write_cloud(tmp_path / "scan.ply", sc.points * 1000.0)
    rc, out, err = _run(capsys, "--model", tmp_path / "pin.stl", "--scene", tmp_path / "scan.ply", "--json",
                        "--units", "auto")
    assert rc == 0, err
    assert "millimetres" in err
    T = np.array(json.loads(out)["T_scene_model"])
    G = sc.T_camera_model
    # the pin is round: compare its top-face centre (origin) and its axis (z), the pick frame
    assert np.linalg.norm(T[:3, 3] - G[:3, 3]) < 0.001
    assert np.degrees(np.arccos(np.clip(T[:3, 2] @ G[:3, 2], -1, 1))) < 1.0


def test_identical_inputs_give_identical_output(capsys):
    """Bit for bit, also with Open3D allowed both cores as in a fresh CLI process (its
    multi-threaded ICP reductions gave last-digit differences in 1 of 3 runs)."""
    o3d.utility.set_max_threads(2)
    try:
        runs = [_run(capsys, "--model", DATA / "bun4.pcd", "--scene", DATA / "bun0.pcd", "--json") for _ in range(3)]
    finally:
        o3d.utility.set_max_threads(1)
    assert [r[0] for r in runs] == [0, 0, 0]
    outs = [json.loads(r[1]) for r in runs]
    for o in outs:
        o.pop("time_ms")
    assert outs[0] == outs[1] == outs[2]


def test_absent_model_exits_3_with_nothing_on_stdout(capsys):
    rc, out, err = _run(capsys, "--model", DATA / "milk.pcd", "--scene", DATA / "bun0.pcd", "--json")
    assert rc == 3 and out == "" and "no credible pose" in err


def test_bad_input_exits_2(tmp_path, capsys):
    (tmp_path / "nan.pcd").write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\n"
                                      "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\nnan nan nan\n")
    for model, scene in ((DATA / "bun4.pcd", tmp_path / "nan.pcd"), (tmp_path / "none.stl", DATA / "bun0.pcd"),
                         (DATA / "bun4.pcd", tmp_path / "empty.ply")):
        if scene.name == "empty.ply":
            scene.write_text("")
        rc, out, err = _run(capsys, "--model", model, "--scene", scene, "--json")
        assert rc == 2 and out == "", err


def test_bop_mesh_in_mm_sampled_all_round_into_a_cluttered_scene(tmp_path, capsys):
    from conftest import SHARED

    model = SHARED / "bop-lmo-sample" / "models_eval" / "obj_000008.ply"
    if not model.exists():
        pytest.skip(f"shared data not found at {model.parent}")
    mesh = io.read_mesh(model, units="mm")
    tpl = Mo.template_from_mesh(mesh, seed=2)
    rng = np.random.default_rng(2)
    T = random_T(2, 0.3)
    T[2, 3] += 0.8
    obj = tpl.points[rng.choice(len(tpl.points), 8000, replace=False)] @ T[:3, :3].T + T[:3, 3]
    boxes = [np.asarray(o3d.geometry.TriangleMesh.create_box(0.1, 0.08, 0.06).sample_points_uniformly(3000).points)
             + T[:3, 3] + rng.uniform(-0.3, 0.3, 3) for _ in range(3)]
    scene = np.vstack([obj, *boxes]) + rng.normal(0, 0.001, (17000, 3))
    io.write_cloud(tmp_path / "scene.ply", scene * 1000.0)
    rc, out, err = _run(capsys, "--model", model, "--scene", tmp_path / "scene.ply", "--json")
    assert rc == 0, err
    ang, dist = pose_error(np.array(json.loads(out)["T_scene_model"]), T)
    assert ang < 1.0 and dist < 0.002


def test_part_absent_from_the_scene_exits_3_although_it_fits_the_clutter(tmp_path, capsys):
    # the L-bracket sought in a view of the gear on a table with clutter: the best pose lays the
    # bracket over a clutter object with plates sticking out where the camera saw the table behind
    # (free-space violations 0.22); its fitness and overlap alone gave confidence 0.40 and exit 0
    bracket = Mo.l_bracket()
    bracket.compute_vertex_normals()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "bracket.ply"), bracket)
    gear = Mo.gear()
    gear.compute_vertex_normals()
    sc = Mo.synthetic_scene(gear, seed=6, noise_sigma=0.001, outlier_fraction=0.01)
    io.write_cloud(tmp_path / "scene.ply", sc.points)
    rc, out, err = _run(capsys, "--model", tmp_path / "bracket.ply", "--scene", tmp_path / "scene.ply", "--json",
                        "--units", "m")
    assert rc == 3, err
    assert out == ""
    assert "no credible pose" in err or "confidence" in err
