"""bench/synth_pallet.py builds physically possible scenes: no two solids interpenetrate."""
import numpy as np


def _scene_meshes(synth, monkeypatch, seed, **kw):
    """The meshes make_scene ray casts (its first render call), without the ray casting."""
    got = []

    def fake_render(meshes, T, intr, window=None):
        if not got:
            got.append(list(meshes))
        u0, v0, u1, v1 = window or (0, 0, intr.width, intr.height)
        h, w = v1 - v0, u1 - u0
        return (np.zeros((h, w), np.float32), -np.ones((h, w), np.int64), np.zeros((h, w), np.int64),
                np.zeros((h, w, 3), np.float32))

    monkeypatch.setattr(synth, "render", fake_render)
    sc = synth.make_scene(np.random.default_rng(seed), **kw)
    return sc, got[0]


def test_overlap_check_sees_interpenetrating_cartons(synth):
    T = np.eye(4)
    T2 = np.eye(4)
    T2[0, 3] = 0.35                      # 5 cm into a 0.4 m carton
    a, b = synth._box_mesh((0.4, 0.3, 0.2), T), synth._box_mesh((0.4, 0.3, 0.2), T2)
    (i, j, d), = synth.solid_overlaps([a, b])
    assert abs(d - 0.05) < 1e-9
    T2[0, 3] = 0.4                       # touching faces are no overlap
    assert synth.solid_overlaps([a, synth._box_mesh((0.4, 0.3, 0.2), T2)]) == []


def test_no_solids_overlap_in_wrong_size_touching_and_stray_scenes(synth, monkeypatch):
    # wrong: 1.25 L cartons at grid cells of L; touching: no gap, 1 deg / 2 mm jitter; stray: the
    # cylinder on a top carton; 0.3 x 0.3 cartons give the widest overhang of 1.25 L rows
    cases = [(s, "wrong") for s in range(400, 406)] + [(s, "touching") for s in range(10, 13)] + [(1076, "stray")]
    long_cartons = 0
    for seed, kind in cases:
        for size in (None, (0.3, 0.3, 0.2)):
            sc, meshes = _scene_meshes(synth, monkeypatch, seed, kind=kind, size=size)
            assert len(meshes) >= 21 + len(sc.boxes)      # floor, 20 pallet parts, cartons (+ cylinder)
            assert synth.solid_overlaps(meshes) == [], (seed, kind, size)
            long_cartons += sum(not b.requested and b.size[0] > 1.2 * sc.box_size[0] for b in sc.boxes)
    assert long_cartons >= 10                              # the 1.25 L cartons are still generated
