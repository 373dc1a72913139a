"""Segmentation on the real mOSD scenes (per-point labels are ground truth): plane removal,
Euclidean clusters, and the split of touching (stacked) boxes that Euclidean clustering merges."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_file

from cellctl.vision.regions import (
    SegmentationParams,
    segment_scene,
    segment_scores,
    split_touching,
)


def _mosd(name):
    import open3d as o3d

    t = o3d.t.io.read_point_cloud(str(shared_file(f"pcl-data/mOSD/{name}.pcd")))
    P = t.point["positions"].numpy().astype(np.float64)
    L = t.point["label"].numpy().ravel()
    ok = np.isfinite(P).all(1)
    P, L = P[ok], L[ok]
    objects = [np.arange(d, d + 10) for d in range(20, 100, 10) if ((L >= d) & (L < d + 10)).any()]
    return P, L, objects


@pytest.mark.parametrize("name", ["learn0", "test16"])
def test_mosd_objects_segmented(name):
    P, L, objects = _mosd(name)
    segs, labels, planes = segment_scene(P)
    assert planes, "the table plane was not removed"
    scores = segment_scores(labels, L, objects)
    for (prec, rec), vals in zip(scores, objects):
        assert prec > 0.9 and rec > 0.9, f"object {vals[0]}: precision {prec:.3f} recall {rec:.3f}"
    assert len(segs) == len(objects)


def test_touching_boxes_need_the_split():
    """test16 has stacked boxes: plain Euclidean clustering merges them (low precision)."""
    P, L, objects = _mosd("test16")
    _, labels, _ = segment_scene(P, SegmentationParams(split=False))
    worst = min(p for p, _ in segment_scores(labels, L, objects))
    assert worst < 0.6


def _step(rng, low_width):
    """A low top (z 0.05, ``low_width`` deep in y) beside a tall block 0.1 deep (y 0.03..0.13): the
    tall block's side wall meets the low top in a concave crease along y."""
    y0 = 0.08 - low_width / 2
    low = np.c_[rng.uniform(0, 0.1, 3000), rng.uniform(y0, y0 + low_width, 3000), np.full(3000, 0.05)]
    tall_top = np.c_[rng.uniform(0.1, 0.2, 3000), rng.uniform(0.03, 0.13, 3000), np.full(3000, 0.15)]
    wall = np.c_[np.full(2000, 0.1), rng.uniform(0.03, 0.13, 2000), rng.uniform(0.05, 0.15, 2000)]
    P = np.r_[low, tall_top, wall]
    N = np.r_[np.tile([0, 0, 1.0], (3000, 1)), np.tile([0, 0, 1.0], (3000, 1)), np.tile([-1.0, 0, 0], (2000, 1))]
    truth = np.r_[np.zeros(3000), np.ones(3000), np.ones(2000)].astype(int)
    return P, N, truth


def test_split_two_touching_cubes():
    """A low cube against a taller, narrower one: the low top runs on past both ends of the crease
    where the tall one's wall stands on it, so they are two objects."""
    P, N, truth = _step(np.random.default_rng(0), low_width=0.16)
    lab = split_touching(P, N, k=10)
    assert len(np.unique(lab[lab >= 0])) == 2
    for t in (0, 1):
        _vals, cnt = np.unique(lab[truth == t], return_counts=True)
        assert cnt.max() / (truth == t).sum() > 0.95


def test_step_of_one_object_not_split():
    """The same crease between faces that end together (a step block, an L-bracket's inner corner)
    is no evidence of two objects: one part."""
    P, N, _ = _step(np.random.default_rng(0), low_width=0.10)
    lab = split_touching(P, N, k=10)
    assert (lab == 0).all()


def test_segment_cli_writes_clusters(tmp_path, capsys):
    from cellctl.cli import main

    scene = shared_file("pcl-data/mOSD/test16.pcd")
    out = tmp_path / "seg"
    assert main(["segment", str(scene), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["clusters"]) == 3
    assert json.loads((out / "summary.json").read_text())["clusters"] == summary["clusters"]
    from cellctl.vision.io import read_cloud

    sizes = sorted(len(read_cloud(c["file"])) for c in summary["clusters"])
    assert sizes == sorted(c["points"] for c in summary["clusters"])
    assert main(["segment", str(scene), "--out", str(out), "--voxel", "0"]) == 2


def _bracket(size, yaw, at):
    """An L-bracket mesh (base plate 20 mm thick, upright plate 10 mm; ``size`` = (length, width,
    height) metres) standing on z = 0, turned by ``yaw`` radians about z, centred at ``at``."""
    import open3d as o3d

    L, W, H = size
    base = o3d.geometry.TriangleMesh.create_box(L, W, 0.02)
    upright = o3d.geometry.TriangleMesh.create_box(0.01, W, H - 0.02)
    upright.translate((0, 0, 0.02))
    m = base + upright
    m.translate((-L / 2, -W / 2, 0))
    c, s = np.cos(yaw), np.sin(yaw)
    m.rotate(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), center=(0, 0, 0))
    m.translate((at[0], at[1], 0))
    return m


def _table_meshes():
    """A table top (z = 0) with two L-brackets, a box and a cylinder, 0.1 m or more apart."""
    import open3d as o3d

    table = o3d.geometry.TriangleMesh.create_box(0.9, 0.9, 0.02)
    table.translate((-0.45, -0.45, -0.02))
    box = o3d.geometry.TriangleMesh.create_box(0.07, 0.05, 0.04)
    box.translate((0.08, 0.1, 0))
    cyl = o3d.geometry.TriangleMesh.create_cylinder(0.025, 0.09)
    cyl.translate((-0.13, 0.12, 0.045))
    return [table, _bracket((0.09, 0.06, 0.06), 0.4, (0.0, -0.02)),
            _bracket((0.07, 0.05, 0.05), 2.6, (0.14, -0.12)), box, cyl]


def _raycast(meshes, T_world_cam, w=360, h=270, f=330.0):
    """Points (camera frame, metres) and geometry ids of a pinhole camera's view (OpenCV axes)."""
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        sc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones(u.shape)], -1).reshape(-1, 3)
    dw = d @ T_world_cam[:3, :3].T
    rays = np.hstack([np.repeat(T_world_cam[None, :3, 3], len(dw), 0), dw]).astype(np.float32)
    r = sc.cast_rays(o3d.core.Tensor(rays))
    t = r["t_hit"].numpy()
    ok = np.isfinite(t)
    return d[ok] * t[ok, None], r["geometry_ids"].numpy()[ok].astype(int)


def _look_at(eye, target=(0.0, 0.0, 0.02)):
    """T_world_cam of a camera at ``eye`` looking at ``target`` (OpenCV axes, world z up)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def _assert_one_segment_per_object(labels, truth, z_world, n_objects):
    """Each object (geometry id 1..n) in one segment; points within the table plane's inlier band
    (z < 12 mm) are removed with the table and not counted."""
    truth = np.where(z_world < 0.012, 0, truth)
    objects = [np.array([g]) for g in range(1, n_objects + 1)]
    for (prec, rec), vals in zip(segment_scores(labels, truth, objects), objects):
        assert prec > 0.9 and rec > 0.9, f"object {vals[0]}: precision {prec:.3f} recall {rec:.3f}"
    assert len(np.unique(labels[labels >= 0])) == n_objects


def test_non_convex_objects_apart_not_split():
    """A camera view (camera at the origin) of L-brackets, a box and a cylinder, none touching:
    the brackets' inner corners are concave creases but no evidence of two objects."""
    rng = np.random.default_rng(1)
    T = _look_at(np.array([-0.3, -0.35, 0.45]))
    P, gid = _raycast(_table_meshes(), T)
    P = P + rng.normal(0, 0.0005, P.shape)
    _segs, labels, planes = segment_scene(P)
    assert planes
    _assert_one_segment_per_object(labels, gid, (P @ T[:3, :3].T + T[:3, 3])[:, 2], 4)


def test_unknown_viewpoint_not_split():
    """Views from six cameras round the table merged in a robot base frame (table top 0.3 m above
    the origin): no single viewpoint, objects seen from all sides; still one segment per object."""
    rng = np.random.default_rng(2)
    meshes = _table_meshes()
    parts, ids = [], []
    for az in np.radians([0, 60, 120, 180, 240, 300]):
        T = _look_at(np.array([0.5 * np.cos(az), 0.5 * np.sin(az), 0.4]))
        Pc, g = _raycast(meshes, T)
        parts.append(Pc @ T[:3, :3].T + T[:3, 3])
        ids.append(g)
    P = np.concatenate(parts)
    P = P + rng.normal(0, 0.0005, P.shape)
    _segs, labels, planes = segment_scene(P + [0.35, -0.1, 0.3])
    assert planes
    _assert_one_segment_per_object(labels, np.concatenate(ids), P[:, 2], 4)


def test_cli_takes_the_pcd_viewpoint(tmp_path, capsys):
    """A camera view stored in the table frame with the camera position in the PCD VIEWPOINT
    header: `cellctl segment` orients normals to it (one cluster per object)."""
    from cellctl.cli import main

    T = _look_at(np.array([-0.3, -0.35, 0.45]))
    Pc, _ = _raycast(_table_meshes(), T)
    Pw = (Pc @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    f = tmp_path / "view.pcd"
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {len(Pw)}\nHEIGHT 1\nVIEWPOINT {T[0, 3]} {T[1, 3]} {T[2, 3]} 1 0 0 0\n"
            f"POINTS {len(Pw)}\nDATA binary\n")
    f.write_bytes(head.encode() + Pw.tobytes())
    assert main(["segment", str(f), "--out", str(tmp_path / "seg"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["viewpoint"] == pytest.approx(T[:3, 3].tolist())
    assert len(summary["clusters"]) == 4


def test_touching_boxes_camera_view_split():
    """A camera view of a box standing on a larger one and a taller, narrower box pressed against
    its side: one Euclidean cluster, three objects (the lower top runs on past both creases)."""
    import open3d as o3d

    def box(sx, sy, sz, x, y, z):
        b = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
        b.translate((x - sx / 2, y - sy / 2, z))
        return b

    table = o3d.geometry.TriangleMesh.create_box(0.9, 0.9, 0.02)
    table.translate((-0.45, -0.45, -0.02))
    meshes = [table, box(0.2, 0.15, 0.06, 0, 0, 0), box(0.1, 0.08, 0.05, -0.03, 0, 0.06),
              box(0.08, 0.12, 0.09, 0.14, 0, 0)]
    T = _look_at(np.array([-0.3, -0.35, 0.45]))
    P, gid = _raycast(meshes, T)
    P = P + np.random.default_rng(3).normal(0, 0.0005, P.shape)
    _, labels, _ = segment_scene(P, SegmentationParams(split=False))
    assert len(np.unique(labels[labels >= 0])) == 1
    _, labels, _ = segment_scene(P)
    _assert_one_segment_per_object(labels, gid, (P @ T[:3, :3].T + T[:3, 3])[:, 2], 3)
