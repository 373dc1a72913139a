"""Command-line contracts under bad input: exit 2 with one message on stderr, no traceback, nothing
written, stdout empty or one standard JSON object. Every case fails at validation (no vision run)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellctl import cli
from cellctl.commands import dumps, fail
from cellctl.frameio import FrameIOError, check_cloud_file

DATA = Path(__file__).resolve().parents[1] / "data"
INTR = {"width": 16, "height": 12, "fx": 14.0, "fy": 14.0, "cx": 7.5, "cy": 5.5}


def _strict(text):
    def refuse(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=refuse)


def run_cli(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if rc != 0:
        assert err.strip(), "a failure must say why on stderr"
    if out.strip() and "--json" in argv:
        assert isinstance(_strict(out), dict)
    return rc, out, err


@pytest.fixture
def depth(tmp_path):
    p = tmp_path / "depth.png"
    cv2.imwrite(str(p), np.zeros((12, 16), np.uint16))
    return p


def _ply(path, pts, fmt="binary_little_endian", cut=None):
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n").encode()
    if fmt == "ascii":
        body = "".join(f"{x:.4f} {y:.4f} {z:.4f}\n" for x, y, z in pts).encode()
    else:
        body = np.asarray(pts, "<f4").tobytes()
    data = head + body
    Path(path).write_bytes(data[:cut] if cut else data)
    return path


def _pcd(path, pts, mode="binary", width=None, cut=None):
    n = len(pts)
    head = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {width or n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n").encode()
    body = ("".join(f"{x} {y} {z}\n" for x, y, z in pts).encode() if mode == "ascii"
            else np.asarray(pts, "<f4").tobytes())
    data = head + body
    Path(path).write_bytes(data[:cut] if cut else data)
    return path


PTS = np.random.default_rng(0).uniform(-0.1, 0.1, (400, 3)) + [0, 0, 1]


@pytest.mark.parametrize("bad, what", [
    ({"width": 16.5}, "width"), ({"width": True}, "width"), ({"fx": float("nan")}, "fx"),
    ({"cx": 1e12}, "principal point"), ({"dist": 0.1}, "dist"), ({"dist": [float("nan"), 0, 0, 0, 0]}, "dist"),
    ({"dist": [0.1, 0.2, 0.3]}, "dist"), ({"fy": -1}, "positive"),
])
def test_detect_boxes_refuses_intrinsics_no_camera_has(capsys, tmp_path, depth, bad, what):
    p = tmp_path / "intr.json"
    p.write_text(json.dumps({**INTR, **bad}))         # NaN written as the NaN Python's json reads
    rc, out, err = run_cli(capsys, "detect-boxes", "--depth", depth, "--intrinsics", p,
                           "--box-size", 0.4, 0.3, 0.25, "--json")
    assert rc == 2 and out == ""
    assert what in err and str(p) in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("bom", [b"", b"\xef\xbb\xbf"], ids=["plain", "utf8-bom"])
def test_detect_boxes_depth_without_valid_pixel_is_a_valid_answer(capsys, tmp_path, depth, bom):
    p = tmp_path / "intr.json"
    p.write_bytes(bom + json.dumps(INTR).encode())
    rc, out, _ = run_cli(capsys, "detect-boxes", "--depth", depth, "--intrinsics", p,
                         "--box-size", 0.4, 0.3, 0.25, "--json")
    o = _strict(out)
    assert rc == 0 and o["boxes"] == [] and isinstance(o["time_ms"], float)


@pytest.mark.parametrize("make", [
    lambda p: _ply(p / "a.ply", PTS, cut=300),
    lambda p: _ply(p / "a.ply", PTS, "ascii", cut=2000),
    lambda p: _pcd(p / "a.pcd", PTS, cut=900),
    lambda p: _pcd(p / "a.pcd", PTS, "ascii", cut=2000),
    lambda p: _pcd(p / "a.pcd", PTS, width=len(PTS) + 10),
], ids=["ply-binary-cut", "ply-ascii-cut", "pcd-binary-cut", "pcd-ascii-cut", "pcd-width-not-points"])
@pytest.mark.parametrize("command", ["measure", "detect-boxes"])
def test_truncated_or_inconsistent_cloud_is_bad_input(capsys, tmp_path, make, command):
    f = make(tmp_path)
    argv = ([command, f] if command == "measure" else
            [command, "--cloud", f, "--box-size", 0.4, 0.3, 0.25]) + ["--json"]
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 2 and ("truncated" in err or "POINTS" in err)
    assert out == "" or "error" in _strict(out)


def test_complete_clouds_pass_the_file_check(tmp_path):
    """No false refusal: the files written by the same helpers uncut, and every PLY / PCD shipped
    with the tests (ascii, binary, binary_compressed, meshes with faces)."""
    files = [_ply(tmp_path / "a.ply", PTS), _ply(tmp_path / "b.ply", PTS, "ascii"),
             _pcd(tmp_path / "c.pcd", PTS), _pcd(tmp_path / "d.pcd", PTS, "ascii")]
    files += sorted(DATA.rglob("*.ply")) + sorted(DATA.rglob("*.pcd"))
    assert len(files) > 4
    for f in files:
        check_cloud_file(f)
    with pytest.raises(FrameIOError):
        check_cloud_file(_ply(tmp_path / "e.ply", PTS, cut=-12))     # one vertex short


@pytest.mark.parametrize("argv, what", [
    (["locate", "--model", "m.stl", "--scene", "s.ply", "--min-confidence", "nan"], "--min-confidence"),
    (["locate", "--model", "m.stl", "--scene", "s.ply", "--min-confidence", "2"], "--min-confidence"),
    (["locate", "--model", "m.stl", "--scene", "s.ply", "--seed", "-1"], "--seed"),
    (["merge-views", "a.ply", "b.ply", "--out", "o.ply", "--seed", "-1"], "--seed"),
    (["recognize", "--model", "m.stl", "--scene", "s.ply", "--sample", "inf"], "--sample"),
    (["recognize", "--model", "m.stl", "--scene", "s.ply", "--max-instances", "0"], "--max-instances"),
    (["segment", "s.ply", "--out", "o", "--voxel", "inf"], "--voxel"),
    (["segment", "s.ply", "--out", "o", "--viewpoint", "nan", "0", "0"], "--viewpoint"),
    (["mesh", "s.ply", "--out", "o.ply", "--hole-size", "nan"], "--hole-size"),
    (["measure", "s.ply", "--largest-cluster", "inf"], "--largest-cluster"),
    (["merge-views", "a.ply", "b.ply", "--out", "o.ply", "--voxel", "nan"], "--voxel"),
    (["calibrate", "handeye", "--dataset", "d", "--mode", "eye-in-hand", "--bootstrap", "-1"], "--bootstrap"),
    (["calibrate", "handeye", "--dataset", "d", "--mode", "eye-in-hand", "--min-corners", "0"], "--min-corners"),
    (["calibrate", "handeye", "--dataset", "d", "--mode", "eye-in-hand", "--robot-sigma-mm", "nan"],
     "--robot-sigma-mm"),
    (["calibrate", "plan", "--mode", "eye-in-hand", "--distance", "0.6", "0.3"], "--distance"),
    (["calibrate", "plan", "--mode", "eye-in-hand", "--max-tilt-deg", "nan"], "--max-tilt-deg"),
])
def test_non_finite_or_out_of_range_options_are_bad_input(capsys, tmp_path, monkeypatch, argv, what):
    monkeypatch.chdir(tmp_path)                      # the files need not exist: options are checked first
    rc, out, err = run_cli(capsys, *argv, "--json")
    assert rc == 2 and what in err
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.ply").exists()


@pytest.mark.parametrize("argv", [
    ["segment", "{cloud}", "--out", "{file}/sub"],
    ["mesh", "{cloud}", "--out", "{file}/m.ply"],
    ["mesh", "{cloud}", "--out", "{dir}"],
    ["merge-views", "{cloud}", "{cloud}", "--out", "{file}/m.ply"],
    ["calibrate", "handeye", "--dataset", "{dir}", "--mode", "eye-in-hand", "--output", "{file}/c.yaml"],
    ["calibrate", "plan", "--mode", "eye-in-hand", "--output", "{file}/p.json"],
], ids=["segment", "mesh-under-file", "mesh-on-dir", "merge-views", "handeye", "plan"])
def test_unwritable_output_is_bad_input_before_any_work(capsys, tmp_path, argv):
    f = tmp_path / "plain.txt"
    f.write_text("x")
    d = tmp_path / "adir.ply"
    d.mkdir()
    cloud = _ply(tmp_path / "c.ply", PTS)
    argv = [a.format(cloud=cloud, file=f, dir=d) for a in argv]
    before = sorted(tmp_path.rglob("*"))
    rc, out, err = run_cli(capsys, *argv, "--json")
    assert rc == 2 and ("--out" in err or "--output" in err)
    assert sorted(tmp_path.rglob("*")) == before


def _box_model(tmp_path):
    import open3d as o3d

    model = tmp_path / "m.stl"
    mesh = o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.03)
    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(str(model), mesh)
    return model


def test_all_points_at_one_place_is_bad_input(capsys, tmp_path):
    scene = _ply(tmp_path / "s.ply", np.tile([[0.1, 0.2, 1.0]], (200, 1)))
    rc, _, err = run_cli(capsys, "recognize", "--model", _box_model(tmp_path), "--scene", scene, "--json",
                         "--no-cache")
    assert rc == 2 and "zero extent" in err


@pytest.mark.parametrize("n", [12, 500])
def test_scene_smaller_than_the_sampling_step_holds_no_instance(capsys, caplog, tmp_path, n):
    """A 20 um scene (or one read as millimetres by mistake) for a 6 cm part: exit 0, no instance,
    a warning (was an IndexError in the scene preparation)."""
    P = np.random.default_rng(1).uniform(-1e-5, 1e-5, (n, 3)) + [0, 0, 1]
    scene = _ply(tmp_path / "s.ply", P)
    rc, out, err = run_cli(capsys, "recognize", "--model", _box_model(tmp_path), "--scene", scene, "--json",
                           "--no-cache")
    assert rc == 0 and _strict(out)["instances"] == [] and "too small to hold an instance" in caplog.text


def test_internal_error_is_one_line_exit_1(capsys, monkeypatch):
    import cellctl.commands.measure as measure

    def boom(args):
        raise RuntimeError("\x1b[1;31m[Open3D Error] broken\nsecond line\x1b[0;m")
    monkeypatch.setattr(measure, "run", boom)
    rc = cli.main(["measure", "x.ply", "--json"])
    out, err = capsys.readouterr()
    assert rc == cli.INTERNAL_ERROR == 1 and out == ""
    assert err.strip().splitlines() == [
        "cellctl measure: internal error: RuntimeError: [Open3D Error] broken second line "
        "(`cellctl -v measure ...` prints the traceback)"]
    rc = cli.main(["-v", "measure", "x.ply"])
    assert rc == 1 and "Traceback" in capsys.readouterr().err


def test_json_output_is_standard_json(capsys):
    assert _strict(dumps({"a": [1.0, float("nan")], "b": {"c": float("inf")}})) == {"a": [1.0, None], "b": {"c": None}}
    assert fail("x", "bad", as_json=True, value=float("nan")) == 2
    out, err = capsys.readouterr()
    assert _strict(out) == {"value": None, "error": "bad"} and err.strip() == "cellctl x: bad"


def test_every_option_of_every_command_has_help():
    import argparse

    missing = []

    def walk(parser, name):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    walk(sp, f"{name} {n}")
            elif not isinstance(a, argparse._HelpAction) and not a.help:
                missing.append(f"{name} {a.option_strings or a.dest}")
    walk(cli.build_parser(), "cellctl")
    assert missing == []


def test_entry_point_unknown_option_and_help():
    exe = Path(sys.executable).with_name("cellctl")
    if not exe.exists():
        pytest.skip(f"no installed entry point next to {sys.executable}")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([str(exe), "detect-boxes", "--box-size", "1", "1", "1", "--bogus"], capture_output=True,
                       text=True, env=env, timeout=60)
    assert r.returncode == 2 and "--bogus" in r.stderr and r.stdout == "" and "Traceback" not in r.stderr
    r = subprocess.run([str(exe), "detect-boxes", "--help"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0
    for opt in ("--depth", "--intrinsics", "--box-size", "--color", "--cam-to-base", "--cloud", "--json"):
        assert opt in r.stdout


@pytest.mark.parametrize("decimals, scale, rc", [(4, 1.0, 0), (2, 1.0, 2), (6, 1.5, 2)])
def test_cam_to_base_rounded_rotation_is_taken_a_scaled_one_is_not(capsys, caplog, tmp_path, depth, decimals, scale, rc):
    from scipy.spatial.transform import Rotation

    # a rotation whose 4-decimal rounding is orthonormal only to > 1e-4 (geometry.T_from_json's tolerance)
    R = Rotation.from_euler("xyz", [148.3, -56.3, 82.1], degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3] = np.round(R, decimals) * scale
    T[:3, 3] = [0.1, 0.2, 2.5]
    e = tmp_path / "extr.json"
    e.write_text(json.dumps({"T_base_camera": T.tolist()}))
    i = tmp_path / "intr.json"
    i.write_text(json.dumps(INTR))
    got, out, err = run_cli(capsys, "detect-boxes", "--depth", depth, "--intrinsics", i, "--cam-to-base", e,
                            "--box-size", 0.4, 0.3, 0.25, "--json")
    assert got == rc
    if rc == 0:
        # the warning goes to the log (stderr in a shell; pytest's log capture here)
        assert "nearest rotation" in err + caplog.text and _strict(out)["boxes"] == []
    else:
        assert "rotation" in err and out == ""


def test_locate_scene_smaller_than_the_voxel_is_no_credible_pose(capsys, tmp_path):
    """Exit 3 with the reason, nothing on stdout (was an Open3D FPFH error: no normals)."""
    P = np.random.default_rng(2).uniform(-1e-5, 1e-5, (500, 3)) + [0, 0, 1]
    scene = _ply(tmp_path / "s.ply", P)
    rc, out, err = run_cli(capsys, "locate", "--model", _box_model(tmp_path), "--scene", scene, "--json",
                           "--cache-dir", tmp_path / "cache")
    assert rc == 3 and out == "" and "too small to hold the model" in err


def test_segment_into_a_used_directory_leaves_only_this_runs_clusters(capsys, tmp_path):
    out = tmp_path / "seg"
    out.mkdir()
    for k in range(5):
        (out / f"cluster_{k:03d}.ply").write_text("stale")
    (out / "notes.txt").write_text("kept")
    rng = np.random.default_rng(3)
    blob = rng.normal(0, 0.01, (600, 3)) + [0, 0, 1]
    rc, stdout, _ = run_cli(capsys, "segment", _ply(tmp_path / "s.ply", blob), "--out", out, "--json",
                            "--planes", 0, "--no-split")
    files = sorted(p.name for p in out.iterdir())
    n = len(_strict(stdout)["clusters"])
    assert rc == 0 and n >= 1
    assert files == sorted([f"cluster_{k:03d}.ply" for k in range(n)] + ["notes.txt", "summary.json"])
    assert all((out / f"cluster_{k:03d}.ply").read_bytes().startswith(b"ply") for k in range(n))


def test_negative_comma_lists_are_option_values(capsys, tmp_path):
    """`--viewpoint -0.2,-0.5,0.7` (the first value negative) is the option's value, not an
    unknown option: it reaches the command's own check (here a NaN makes it bad input)."""
    scene = _ply(tmp_path / "s.ply", PTS)
    rc, out, err = run_cli(capsys, "recognize", "--model", _box_model(tmp_path), "--scene", scene,
                           "--viewpoint", "-0.2,-0.5,nan", "--json", "--no-cache")
    assert rc == 2 and "--viewpoint must be x,y,z" in err and "expected one argument" not in err
    rc, out, err = run_cli(capsys, "recognize", "--model", _box_model(tmp_path), "--scene", scene,
                           "--viewpoint", "-0.2,-0.5,0.7", "--json", "--no-cache")
    assert rc in (0, 3) and "expected one argument" not in err


def test_flat_model_cloud_is_no_internal_error(capsys, tmp_path):
    """A model that is one flat patch (no 3D hull) is recognised or not, but never exit 1."""
    rng = np.random.default_rng(3)
    flat = np.c_[rng.uniform(0, 0.05, (40, 2)), np.zeros(40)]
    scene = np.r_[flat + [0.1, 0.0, 0.8], rng.uniform(-0.2, 0.2, (800, 3)) + [0, 0, 0.9]]
    rc, out, err = run_cli(capsys, "recognize", "--model", _ply(tmp_path / "m.ply", flat), "--scene",
                           _ply(tmp_path / "s.ply", scene), "--json", "--no-cache")
    assert rc in (0, 3) and "internal error" not in err
