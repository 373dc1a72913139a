"""Segmentation on the real mOSD scenes (per-point labels are ground truth): plane removal,
Euclidean clusters, and the split of touching (stacked) boxes that Euclidean clustering merges."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_file

from cellctl.vision.regions import SegmentationParams, segment_scene, segment_scores, split_touching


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
        vals, cnt = np.unique(lab[truth == t], return_counts=True)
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
