"""Parts with a near-continuous symmetry: a stepped shaft whose only asymmetric feature is a small
key. Every roll about the axis fits the round bulk; the roll reported must be the one the key
decides (round 17: ``recognize_roll``)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import pose_error

from cellctl.vision import recognize as rec
from cellctl.vision import recognize_roll as roll
from cellctl.vision.recognize_synth import cad_part, random_bin

KEY = (0.004, 0.004, 0.016)   # key width (x), depth (y), length (z), metres


def _cyl(r, h, z0):
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=72, split=8)
    m.translate([0.0, 0.0, z0 + h / 2])
    return m


def keyed_shaft(key=True):
    """A stepped shaft (12 mm radius over 45 mm, 8 mm over 50 mm) with a key (``KEY``) standing
    2.5 mm proud of the thin step, as concatenated meshes (metres, centred on the box centre)."""
    m = _cyl(0.012, 0.045, 0.0) + _cyl(0.008, 0.050, 0.045)
    if key:
        k = o3d.geometry.TriangleMesh.create_box(*KEY).subdivide_midpoint(2)
        k.translate([-KEY[0] / 2, 0.008 + 0.0025 - KEY[1], 0.060])
        m = m + k
    m.translate(-m.get_axis_aligned_bounding_box().get_center())
    m.compute_triangle_normals()
    m.compute_vertex_normals()
    return m


@pytest.fixture(scope="module")
def shaft():
    mesh = keyed_shaft()
    return mesh, rec.prepare_model(mesh=mesh).warm()


def test_roll_axis_found_only_for_a_keyed_solid_of_revolution(shaft):
    """The shaft's axis is found from the model (its long box edge) with the key as the band's
    feature; the same shaft without a key (every roll the same pose), and the bench's CAD part
    have none."""
    mesh, model = shaft
    ax = rec._model_box(model)[0]
    axis = roll.roll_axis(model, ax, rec._model_box(model)[1])
    assert axis is not None
    assert abs(abs(axis[0] @ np.array([0.0, 0.0, 1.0])) - 1.0) < 1e-3
    kp = axis[4]   # band surface: around the key's height on the thin step
    z_key = 0.060 + KEY[2] / 2 - (0.095 / 2)
    assert np.all(np.abs(kp[:, 2] - z_key) < KEY[2] / 2 + model.step)
    for other in (keyed_shaft(key=False), cad_part()):
        m = rec.prepare_model(mesh=other)
        a, mid = rec._model_box(m)
        assert roll.roll_axis(m, a, mid) is None


def _key_points(points, T):
    """Scene points on the proud part of the key of the instance at true pose ``T``."""
    q = (points - T[:3, 3]) @ T[:3, :3]
    z0 = 0.060 - 0.095 / 2     # the key's start along the axis (centred frame)
    inside = ((np.abs(q[:, 0]) < KEY[0] / 2 + 5e-4) & (q[:, 1] > 0.0085) & (q[:, 1] < 0.011)
              & (q[:, 2] > z0 - 5e-4) & (q[:, 2] < z0 + KEY[2] + 5e-4))
    return int(inside.sum())


@pytest.mark.parametrize("seed", [4, 7])
def test_key_decides_the_roll(shaft, seed):
    """Every shaft at least half visible whose key shows (20 scene points or more on it) is found
    with its roll (2 deg, 1% of the diameter); no false instance. Before the roll search (round
    17) 2 of 4 (seed 4) and 2 of 6 (seed 7) came out right, the others rolled by 4-44 deg."""
    mesh, model = shaft
    sc = random_bin(mesh, 6, seed=seed, spread=0.9, noise=0.0006)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    found = rec.recognize(model, sc.points, viewpoint=vp)
    want = {k for k, v in enumerate(sc.visible) if v >= 0.5 and _key_points(sc.points, sc.poses[k]) >= 20}
    assert want, "no shaft shows its key (the scene does not test the roll)"
    right = set()
    for inst in found:
        errs = [pose_error(inst.T_scene_model, T, model.centre) for T in sc.poses]
        k = int(np.argmin([e[1] for e in errs]))
        assert errs[k][1] < 0.05 * model.diameter, f"false instance {errs[k][1] * 1000:.1f} mm from any shaft"
        if errs[k][0] < 2.0 and errs[k][1] < 0.01 * model.diameter:
            right.add(k)
    assert want <= right, f"shafts {sorted(want - right)} found rolled or missed (of {sorted(want)})"


def test_model_file_keeps_roll_axis(shaft, tmp_path):
    """The roll axis and its band surface are stored in the prepared model's file (the CLI's
    cache; the fine surface they come from is not), so a cached model finds the same rolls."""
    _, model = shaft
    f = tmp_path / "shaft.npz"
    rec.save_model(model, f)
    back = rec.load_model(f)
    a, b = model._cache["roll_axis"], back._cache["roll_axis"]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    m = rec.prepare_model(mesh=cad_part()).warm()
    rec.save_model(m, f)
    assert "roll_axis" not in rec.load_model(f)._cache   # no near-symmetry: never looked for


def test_model_file_keeps_turn_features(tmp_path):
    """A part with discrete near-symmetries (the plate with an off-centre hole: quarter turns and
    flips) has no roll axis; the points where its turns differ from it (the hole and its images)
    and the fine surface there are stored in the model's file like the roll axis."""
    from test_recognize_symmetry import holed_plate

    model = rec.prepare_model(mesh=holed_plate()).warm()
    assert model._cache["roll_axis"] is False
    D, sp, sn, spacing = model._cache["turn_feat"]
    # every feature point lies at the hole or at one of its images under the turns
    holes = np.array([[x, y] for x in (0.016, -0.016) for y in (0.012, -0.012)]
                     + [[y, x] for x in (0.016, -0.016) for y in (0.012, -0.012)])
    d = np.min(np.linalg.norm((D[:, None, :2] - model.centre[:2]) - holes[None], axis=2), axis=1)
    assert np.all(d < 0.004 + model.step), f"feature points {np.sum(d >= 0.004 + model.step)} away from the holes"
    f = tmp_path / "plate.npz"
    rec.save_model(model, f)
    back = rec.load_model(f)
    assert all(np.array_equal(x, y) for x, y in zip(model._cache["turn_feat"], back._cache["turn_feat"]))
