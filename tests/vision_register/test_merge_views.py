"""`cellctl merge-views`: pairwise registration + pose graph on real bunny scans."""
from __future__ import annotations

import json

import numpy as np
from conftest import DATA, T_BUN0_BUN4, pose_error

from cellctl.cli import main
from cellctl.vision import io

T_000_315 = np.array([[0.704559271, -0.014578006, -0.709495395, -0.006460170],
                      [0.021481809, 0.999768927, 0.000790097, -0.000013612],
                      [0.709319931, -0.015797915, 0.704709629, -0.012906400], [0, 0, 0, 1.0]])


def _run(capsys, *argv):
    rc = main(["merge-views", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_two_pcl_bunny_views_merge_in_the_first_views_frame(tmp_path, capsys):
    rc, out, err = _run(capsys, DATA / "bun0.pcd", DATA / "bun4.pcd", "--out", tmp_path / "m.ply", "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert np.allclose(res["T_model_view"][0], np.eye(4))
    ang, dist = pose_error(np.array(res["T_model_view"][1]), T_BUN0_BUN4)
    assert ang < 2.0 and dist < 0.0025
    merged = io.read_cloud(tmp_path / "m.ply")
    assert len(merged) == res["points"] > 300 and merged.normals is not None


def test_three_stanford_scans_with_pose_graph(shared_bunny, tmp_path, capsys):
    """Accurate poses, and bit-identical ones in a second run with Open3D allowed both cores as in
    a fresh CLI process (its threaded ICP and pose graph gave last-digit differences)."""
    import open3d as o3d

    views = [shared_bunny / f"bun{a}.ply" for a in ("000", "045", "315")]
    o3d.utility.set_max_threads(2)
    try:
        runs = [_run(capsys, *views, "--out", tmp_path / f"bunny{i}.pcd", "--json") for i in range(2)]
    finally:
        o3d.utility.set_max_threads(1)
    assert [r[0] for r in runs] == [0, 0], runs[0][2]
    res, res2 = (json.loads(r[1]) for r in runs)
    assert res["T_model_view"] == res2["T_model_view"] and res["T_model_view"][0] == np.eye(4).tolist()
    assert (tmp_path / "bunny0.pcd").read_bytes() == (tmp_path / "bunny1.pcd").read_bytes()
    for k, G in ((1, T_BUN0_BUN4), (2, T_000_315)):
        ang, dist = pose_error(np.array(res["T_model_view"][k]), G)
        assert ang < 0.5 and dist < 0.001, (k, ang, dist)


def test_bad_input_exits_2(tmp_path, capsys):
    assert _run(capsys, DATA / "bun0.pcd", "--out", tmp_path / "m.ply")[0] == 2
    assert _run(capsys, DATA / "bun0.pcd", tmp_path / "missing.pcd", "--out", tmp_path / "m.ply")[0] == 2
    assert _run(capsys, DATA / "bun0.pcd", DATA / "bun4.pcd", "--out", tmp_path / "m.txt")[0] == 2
    assert not (tmp_path / "m.ply").exists()


def test_millimetre_views_give_a_millimetre_model(tmp_path, capsys):
    # the same two bunny views written in millimetres: the merged model comes back in millimetres
    # and lies on the first view (read with --units mm it matches the metre result)
    for name in ("bun0", "bun4"):
        io.write_cloud(tmp_path / f"{name}_mm.pcd", io.read_cloud(DATA / f"{name}.pcd").points * 1000.0)
    rc, out, err = _run(capsys, tmp_path / "bun0_mm.pcd", tmp_path / "bun4_mm.pcd", "--out", tmp_path / "m.ply",
                        "--units", "mm", "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["unit"] == "mm"
    ang, dist = pose_error(np.array(res["T_model_view"][1]), T_BUN0_BUN4)   # transforms in metres
    assert ang < 2.0 and dist < 0.0025
    from scipy.spatial import cKDTree

    merged_mm = io.read_cloud(tmp_path / "m.ply", units="m").points           # raw file numbers
    view0_mm = io.read_cloud(tmp_path / "bun0_mm.pcd", units="m").points
    assert np.linalg.norm(merged_mm.max(0) - merged_mm.min(0)) > 100.0       # a ~150 mm bunny, not 0.15
    d, _ = cKDTree(view0_mm).query(merged_mm)
    assert np.median(d) < 2.0                                                 # mm: on the first view
