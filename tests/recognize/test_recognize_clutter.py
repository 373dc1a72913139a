"""Hypothesis verification against clutter of other sizes: a box-like part must not be reported on
boxes of different dimensions (the camera sees past where the part would overhang them), two
instances that would interpenetrate grossly cannot both be accepted, and two whose surfaces only
cut into each other can, when each is carried by its own scene evidence."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from cellctl.vision import recognize as rec
from cellctl.vision.recognize_synth import render


def _box(size, R, xy):
    """A box mesh (metres) with its bottom face centred on ``xy``, rotated by ``R`` about that
    centre and lifted to rest on z = 0; returns (mesh, T_world_model), the model origin at the
    box corner (as create_box)."""
    sx, sy, sz = size
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate((-sx / 2, -sy / 2, 0.0))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (xy[0], xy[1], 0.0)
    m.transform(T)
    dz = -np.asarray(m.vertices)[:, 2].min()
    m.translate((0.0, 0.0, dz))
    T[2, 3] += dz
    corner = np.eye(4)
    corner[:3, 3] = (-sx / 2, -sy / 2, 0.0)
    return m, T @ corner


@pytest.fixture(scope="module")
def block():
    return rec.prepare_model(mesh=o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.03))


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_block_not_reported_on_boxes_of_other_size(block, seed):
    """One 60x40x30 mm block among three standing 50x40x60 mm boxes: the block is found and
    nothing is reported on the boxes (a block fitted on a box top overhangs its 50 mm side)."""
    rng = np.random.default_rng(seed)
    meshes = []
    for xy in [(-0.07, -0.05), (0.07, -0.05), (-0.07, 0.06)]:
        R = Rotation.from_euler("z", rng.uniform(0, np.pi)).as_matrix()
        meshes.append(_box((0.05, 0.04, 0.06), R, xy)[0])
    R = Rotation.from_euler("xyz", [0.5, 0.3, rng.uniform(0, 3)]).as_matrix()
    m, T_world_block = _box((0.06, 0.04, 0.03), R, (0.07, 0.06))
    meshes.append(m)
    K = np.array([[286.0, 0, 160], [0, 286.0, 120], [0, 0, 1]])
    pts, gidx, _, T_wc = render(meshes, 0.4, K=K, shape=(240, 320), height=0.5, noise=0.0005, rng=rng)
    vp = rec.estimate_viewpoint(pts, gidx, (240, 320))
    found = rec.recognize(block, pts, viewpoint=vp)
    T_true = np.linalg.inv(T_wc) @ T_world_block
    c_true = T_true[:3, :3] @ block.centre + T_true[:3, 3]
    dists = [np.linalg.norm(i.T_scene_model[:3, :3] @ block.centre + i.T_scene_model[:3, 3] - c_true)
             for i in found]
    assert any(d < 0.05 * block.diameter for d in dists), f"block not found (centre errors {dists})"
    assert len(found) == 1, f"instances on the clutter boxes: centre errors {np.round(dists, 3)} m, " \
                            f"scores {[round(i.score, 3) for i in found]}"


def test_interpenetrating_poses_conflict(block):
    """A pose shifted by a third of the block into another cannot coexist with it; the same
    block placed face to face beside it can."""
    T = np.eye(4)
    U = np.eye(4)
    U[0, 3] = 0.02           # 20 mm into a 60 mm long block
    assert rec._interpenetrate(block, T, U)
    V = np.eye(4)
    V[0, 3] = 0.0605         # beside it, 0.5 mm apart
    assert not rec._interpenetrate(block, T, V)
    assert not rec._interpenetrate(block, V, T)


def _cutting_blocks():
    """Two 60x40x30 mm blocks on the floor whose corners cut about 12% of the surface samples
    into each other (a pile generated without a collision test, or touching parts seen with
    noisy poses): (meshes, T_world_model of each)."""
    m1, T1 = _box((0.06, 0.04, 0.03), Rotation.from_euler("xyz", [0.5, 0.3, 0.2]).as_matrix(), (0.0, 0.0))
    m2, T2 = _box((0.06, 0.04, 0.03), Rotation.from_euler("xyz", [-0.5, -0.3, 0.9]).as_matrix(),
                  (0.034 * np.cos(4.0), 0.034 * np.sin(4.0)))
    return [m1, m2], [T1, T2]


def test_blocks_cutting_into_each_other_both_found(block):
    """Both blocks of a pair whose surfaces cut into each other are found (each is carried by its
    own scene surface); nothing else is reported."""
    meshes, poses = _cutting_blocks()
    assert rec._cut_into(block, poses[0], poses[1]) or rec._cut_into(block, poses[1], poses[0])
    K = np.array([[286.0, 0, 160], [0, 286.0, 120], [0, 0, 1]])
    pts, gidx, _, T_wc = render(meshes, 0.4, K=K, shape=(240, 320), height=0.5, noise=0.0005,
                                rng=np.random.default_rng(1))
    found = rec.recognize(block, pts, viewpoint=rec.estimate_viewpoint(pts, gidx, (240, 320)))
    assert len(found) == 2, f"{len(found)} instances, scores {[round(i.score, 3) for i in found]}"
    for T in poses:
        T_true = np.linalg.inv(T_wc) @ T
        c_true = T_true[:3, :3] @ block.centre + T_true[:3, 3]
        err = min(np.linalg.norm(i.T_scene_model[:3, :3] @ block.centre + i.T_scene_model[:3, 3] - c_true)
                  for i in found)
        assert err < 0.05 * block.diameter, f"block at {np.round(c_true, 3)} not found ({err * 1000:.1f} mm)"


def _candidate(T, centre, support, base):
    chk = rec._Check(fitness=base, vfrac=0.0, evidence=1.0, rmse=0.0, support=np.asarray(support),
                     explained=np.zeros(0, np.int64), loose=np.zeros(0, np.int64), smooth=np.zeros(0, bool))
    return rec._Candidate(T, "ppf", chk, T[:3, :3] @ centre + T[:3, 3])


def test_conflict_rule_between_candidates(block):
    """Candidates whose solids cut into each other coexist only when each passes on the scene
    evidence the other does not share; more than half of one solid inside the other (a block
    pushed a third into another) is a conflict whatever the evidence."""
    from types import SimpleNamespace

    scene = SimpleNamespace(fine=np.zeros((200, 3)), all_points=np.zeros((200, 3)))
    sel = rec._Selection(block, scene, rec.RecognitionParams(), 10)
    _, (T1, T2) = _cutting_blocks()
    a = _candidate(T1, block.centre, np.arange(0, 80), 0.9)
    assert not sel._pair_conflict(a, _candidate(T2, block.centre, np.arange(100, 180), 0.9))
    # the second one holds only through points the first explains as well (25% shared, score 0.5)
    weak = _candidate(T2, block.centre, np.concatenate([np.arange(60, 80), np.arange(100, 160)]), 0.5)
    assert sel._pair_conflict(a, weak)
    U = np.eye(4)
    U[0, 3] = 0.02           # 20 mm into a 60 mm long block, both strongly supported
    b = _candidate(np.eye(4), block.centre, np.arange(0, 80), 0.9)
    assert sel._pair_conflict(b, _candidate(U, block.centre, np.arange(100, 180), 0.9))
    V = np.eye(4)
    V[0, 3] = 0.0605         # beside it
    assert not sel._pair_conflict(b, _candidate(V, block.centre, np.arange(100, 180), 0.45))
