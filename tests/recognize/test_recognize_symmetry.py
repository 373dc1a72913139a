"""Near-symmetric parts: a square plate whose only asymmetric feature is a small off-centre
through-hole (4-fold and flip symmetric without it). The pose reported must be the one the hole
decides, not a turn of it by a quarter or a flip that fits the symmetric bulk equally well."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import pose_error

from cellctl.vision import recognize as rec
from cellctl.vision.recognize_synth import cad_part, random_bin


def holed_plate(size=0.06, thick=0.010, hole=0.008, at=(0.016, 0.012)):
    """A size x size x thick plate (metres, centred) with a square through-hole of side ``hole``
    centred at ``at``: faces as quads on the 4 x 4 grid of the outline and the hole's edges."""
    xs = [-size / 2, at[0] - hole / 2, at[0] + hole / 2, size / 2]
    ys = [-size / 2, at[1] - hole / 2, at[1] + hole / 2, size / 2]
    z0, z1 = -thick / 2, thick / 2
    V, F = [], []

    def quad(p, n):
        p = [np.asarray(q, float) for q in p]
        if np.cross(p[1] - p[0], p[2] - p[0]) @ np.asarray(n, float) < 0:
            p = p[::-1]
        b = len(V)
        V.extend(p)
        F.extend([[b, b + 1, b + 2], [b, b + 2, b + 3]])

    for i in range(3):
        for j in range(3):
            if (i, j) != (1, 1):
                for z, n in ((z1, (0, 0, 1)), (z0, (0, 0, -1))):
                    quad([(xs[i], ys[j], z), (xs[i + 1], ys[j], z), (xs[i + 1], ys[j + 1], z), (xs[i], ys[j + 1], z)], n)
    for i in range(3):      # outer walls
        for y, n in ((ys[0], (0, -1, 0)), (ys[3], (0, 1, 0))):
            quad([(xs[i], y, z0), (xs[i + 1], y, z0), (xs[i + 1], y, z1), (xs[i], y, z1)], n)
        for x, n in ((xs[0], (-1, 0, 0)), (xs[3], (1, 0, 0))):
            quad([(x, ys[i], z0), (x, ys[i + 1], z0), (x, ys[i + 1], z1), (x, ys[i], z1)], n)
    for y, n in ((ys[1], (0, 1, 0)), (ys[2], (0, -1, 0))):      # hole walls, facing into the hole
        quad([(xs[1], y, z0), (xs[2], y, z0), (xs[2], y, z1), (xs[1], y, z1)], n)
    for x, n in ((xs[1], (1, 0, 0)), (xs[2], (-1, 0, 0))):
        quad([(x, ys[1], z0), (x, ys[2], z0), (x, ys[2], z1), (x, ys[1], z1)], n)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(V)), o3d.utility.Vector3iVector(np.array(F)))
    m.compute_triangle_normals()
    m.compute_vertex_normals()
    return m


@pytest.fixture(scope="module")
def plate():
    mesh = holed_plate()
    return mesh, rec.prepare_model(mesh=mesh)


def test_near_symmetries_of_plate_and_asymmetric_part(plate):
    """The plate's turns that fit its surface: three quarter turns about the face normal and four
    flips (seven); the bench's CAD part has none (no rival poses are added for it)."""
    _, model = plate
    S = rec._near_symmetries(model)
    assert len(S) == 7
    n = rec._model_box(model)[0]
    normal = n[np.argmin([np.ptp(model.points @ a) for a in n])]
    angles = sorted(round(float(np.degrees(np.arccos(np.clip((np.trace(F[:3, :3]) - 1) / 2, -1, 1))))) for F in S)
    assert angles == [90, 90, 180, 180, 180, 180, 180]
    quarter = [F for F in S if abs(np.trace(F[:3, :3]) - 1.0) < 0.1]   # 90 deg turns
    assert all(abs(abs(F[:3, :3] @ normal @ normal) - 1.0) < 1e-3 for F in quarter)
    assert len(rec._near_symmetries(rec.prepare_model(mesh=cad_part()))) == 0


@pytest.mark.parametrize("seed", [1, 2])
def test_hole_decides_the_turn(plate, seed):
    """Every plate at least half visible is found with the hole where it is (2 deg, 1% of the
    diameter), none reported twice or where there is none. Before the symmetry-breaking cost
    (round 14) 5 of 6 (seed 1) and 3 of 6 (seed 2) came out right, the others turned."""
    mesh, model = plate
    sc = random_bin(mesh, 6, seed=seed, spread=0.9, shape=(240, 320), fx=286.0, noise=0.0008)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    found = rec.recognize(model, sc.points, viewpoint=vp)
    want = {k for k, v in enumerate(sc.visible) if v >= 0.5}
    right = set()
    for inst in found:
        errs = [pose_error(inst.T_scene_model, T, model.centre) for T in sc.poses]
        k = int(np.argmin([e[1] for e in errs]))
        assert errs[k][1] < 0.05 * model.diameter, f"false instance {errs[k][1] * 1000:.1f} mm from any plate"
        if errs[k][0] < 2.0 and errs[k][1] < 0.01 * model.diameter:
            assert k not in right, "one plate reported twice"
            right.add(k)
    assert want <= right, f"plates {sorted(want - right)} found turned or missed (visible {sc.visible.round(2)})"


def test_model_file_keeps_turns_and_solid(plate, tmp_path):
    """The near-symmetric turns and the solid are stored in the prepared model's file (the CLI's
    cache), so a call with a cached model does not build them again: the same arrays come back."""
    _, model = plate
    model.warm()
    f = tmp_path / "plate.npz"
    rec.save_model(model, f)
    back = rec.load_model(f)
    assert np.array_equal(back._cache["near_sym"], rec._near_symmetries(model))
    occ, lo, cell, cells = rec._interior(model)
    occ2, lo2, cell2, cells2 = back._cache["interior"]
    assert occ2.dtype == bool and np.array_equal(occ2, occ) and np.array_equal(lo2, lo)
    assert cell2 == cell and np.array_equal(cells2, cells)
