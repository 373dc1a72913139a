"""Measurement (minimal oriented bounding box) and meshing with CAD export (PLY/STL/OBJ/DXF)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_file
from scipy.spatial.transform import Rotation

from cellctl.vision.measure import minimal_box, pca_box
from cellctl.vision.mesh import boundary_edges, read_dxf_faces, reconstruct, write_mesh


def _box_surface(dims, n, rng):
    f = rng.random((n, 3)) - 0.5
    ax = rng.integers(0, 3, n)
    f[np.arange(n), ax] = np.sign(f[np.arange(n), ax])
    f[np.arange(n), ax] *= 0.5
    return f * dims


def test_minimal_box_beats_pca_on_skewed_sampling():
    """Uneven sampling tilts the PCA axes; the minimal box recovers the true 300 x 200 x 100 mm."""
    rng = np.random.default_rng(1)
    P = _box_surface(np.array([0.3, 0.2, 0.1]), 6000, rng)
    P = np.r_[P, P[(P[:, 0] > 0.1) & (P[:, 1] > 0.05)][:3000]]
    R = Rotation.random(random_state=7).as_matrix()
    Q = P @ R.T + [0.5, -0.2, 1.0]
    box, pca = minimal_box(Q)
    assert np.allclose(box.dimensions, [0.3, 0.2, 0.1], atol=0.002), box.dimensions
    assert np.allclose(box.centre, [0.5, -0.2, 1.0], atol=0.002)
    assert box.volume < pca.volume
    q = (Q - box.centre) @ box.axes
    assert np.all(np.abs(q) <= box.dimensions / 2 + 1e-7)
    assert np.isclose(np.linalg.det(box.axes), 1.0)


def test_measure_rejects_degenerate():
    with pytest.raises(ValueError):
        minimal_box(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        pca_box(np.zeros((3, 3))) and minimal_box(np.c_[np.random.default_rng(0).random((50, 2)), np.zeros(50)])


def test_measure_cli(tmp_path, capsys):
    from cellctl.cli import main
    from cellctl.vision.io import write_cloud

    rng = np.random.default_rng(2)
    P = _box_surface(np.array([0.40, 0.30, 0.25]), 5000, rng) @ Rotation.from_euler("z", 30, degrees=True).as_matrix().T
    f = tmp_path / "box.ply"
    write_cloud(f, P * 1000.0)        # a file in millimetres: --units auto must see it
    assert main(["measure", str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.allclose(out["dimensions"], [0.40, 0.30, 0.25], atol=0.003)
    assert out["volume"] <= out["pca"]["volume"] + 1e-9
    assert main(["measure", str(tmp_path / "missing.ply"), "--json"]) == 2


def _sphere(n=4000, r=0.05, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * r, v


def test_poisson_sphere_area_and_dxf_roundtrip(tmp_path):
    P, N = _sphere()
    mesh = reconstruct(P, N, method="poisson", depth=6, density_quantile=0.0)
    area = mesh.get_surface_area()
    assert abs(area - 4 * np.pi * 0.05 ** 2) / (4 * np.pi * 0.05 ** 2) < 0.05
    f = tmp_path / "sphere.dxf"
    write_mesh(f, mesh)
    faces, units = read_dxf_faces(f)
    assert units == "4" and len(faces) == len(mesh.triangles)
    V = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)] * 1000.0
    assert np.allclose(faces[:, :3], V, atol=1e-5)
    assert np.allclose(faces[:, 3], faces[:, 2])


def test_ball_pivoting_fills_small_holes(tmp_path):
    P, N = _sphere(6000)
    keep = ~(P[:, 2] > 0.048)            # a small cap missing: a hole to close
    mesh_open = reconstruct(P[keep], N[keep], method="ball_pivoting", hole_size=0.0)
    mesh_filled = reconstruct(P[keep], N[keep], method="ball_pivoting", hole_size=0.1)
    assert boundary_edges(mesh_filled) < boundary_edges(mesh_open)
    for ext in (".ply", ".stl", ".obj"):
        write_mesh(tmp_path / f"m{ext}", mesh_filled)
        assert (tmp_path / f"m{ext}").stat().st_size > 1000


def test_mesh_cli_real_bunny(tmp_path, capsys):
    from cellctl.cli import main

    src = shared_file("pcl/bun0.pcd")
    out = tmp_path / "bunny.stl"
    assert main(["mesh", str(src), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["triangles"] > 500 and out.stat().st_size > 10000
    assert main(["mesh", str(src), "--out", str(tmp_path / "x.step")]) == 2


def test_poisson_is_deterministic():
    """The same cloud gives the same mesh in every run (audit: triangle counts varied run to run)."""
    P, N = _sphere(8000, seed=3)
    P = P + np.random.default_rng(4).normal(0, 0.0005, P.shape)
    a = reconstruct(P, N, method="poisson", depth=7)
    b = reconstruct(P, N, method="poisson", depth=7)
    assert len(a.triangles) == len(b.triangles)
    assert np.array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    assert np.array_equal(np.asarray(a.triangles), np.asarray(b.triangles))
