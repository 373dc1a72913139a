"""An empty pallet gives no box, also when the requested cartons are about as high as the pallet.

A front view from above the deck (outside audit, empty_front_7247: 0.5 x 0.3 x 0.12 cartons, the
camera 1.3 m high, 1.7 m away) saw the deck as the tops of flat cartons standing on the bottom
boards (0.144 - 0.022 = 0.122 m) and the floor seen through the deck's gaps as their support:
2 false boxes. A carton is solid; under a pallet's deck the fork openings show the floor through
the volume such a box would fill (``boxsupport._see_through``)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support

SIZES = [(0.5, 0.3, 0.12), (0.4, 0.3, 0.14), (0.6, 0.4, 0.15), (0.35, 0.25, 0.10), (0.4, 0.3, 0.25)]


def _eur_pallet(synth, T):
    """EUR pallet 1.2 x 0.8 x 0.144: 5 deck boards and 3 bottom boards along the length, 3 boards
    across on 9 blocks (22 / 78 / 22 / 22 mm)."""
    parts = [((1.2, w, 0.022), (0.0, y, 0.133)) for y, w in
             ((-0.3275, 0.145), (-0.1725, 0.1), (0.0, 0.145), (0.1725, 0.1), (0.3275, 0.145))]
    for x in (-0.5275, 0.0, 0.5275):
        parts.append(((0.145, 0.8, 0.022), (x, 0.0, 0.111)))
        parts += [((0.145, 0.145, 0.078), (x, y, 0.061)) for y in (-0.3275, 0.0, 0.3275)]
    parts += [((1.2, 0.145, 0.022), (0.0, y, 0.011)) for y in (-0.3275, 0.0, 0.3275)]
    out = []
    for size, c in parts:
        Tp = np.eye(4)
        Tp[:3, 3] = c
        out.append(synth._box_mesh(size, T @ Tp))
    return out


def _empty_scene(synth, seed, view):
    rng = np.random.default_rng(seed)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    T_fp = np.eye(4)
    a = rng.uniform(-0.2, 0.2)
    T_fp[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    meshes = [synth._box_mesh((12.0, 12.0, 0.02), floor)] + _eur_pallet(synth, T_fp)
    if view == "top":
        intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
        eye = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(1.8, 2.6)])
        T_bc = synth.look_at(eye, eye - [0.0, 0.0, 1.0], up=(0, 1, 0))
    else:
        intr = Intrinsics(1280, 1024, 1195.0, 1195.0, 639.5, 511.5)
        # in front of the long (+y) or the short (-x) side, above the deck, looking down 20-25 deg
        side = np.array([0.0, 1.0, 0.0]) if view == "front_long" else np.array([-1.0, 0.0, 0.0])
        half = 0.4 if view == "front_long" else 0.6
        eye = side * (half + rng.uniform(1.5, 1.9)) + np.array([0.0, 0.0, rng.uniform(1.1, 1.4)])
        pitch = math.radians(rng.uniform(20.0, 25.0))
        T_bc = synth.look_at(eye, eye + np.append(-side[:2] * math.cos(pitch), -math.sin(pitch)))
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    return synth.tof_noise(depth, rng), intr, T_bc


@pytest.mark.parametrize("seed,view", [(0, "front_long"), (5, "front_long"), (4, "front_short"), (5, "top")])
def test_no_box_on_an_empty_pallet(synth, seed, view):
    depth, intr, T_bc = _empty_scene(synth, seed, view)
    for size in SIZES:
        dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
        kept = verify_support(dets, depth, intr, T_base_camera=T_bc, box_size=size).kept
        assert kept == [], (size, [np.round(d.T[:3, 3], 3).tolist() for d in kept])


def test_solid_box_not_refused(synth):
    """The same camera over a pallet with one layer of flat cartons: each carton seen whole is found
    (the solid-volume test passes a carton that is there)."""
    rng = np.random.default_rng(7)
    size = (0.4, 0.3, 0.14)
    stack = synth.make_stack(rng, size, layers=1, interlock=False, gap=0.004)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((12.0, 12.0, 0.02), floor)] + _eur_pallet(synth, np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in stack]
    intr = Intrinsics(1280, 1024, 1195.0, 1195.0, 639.5, 511.5)
    eye = np.array([0.0, 2.1, 1.3])
    pitch = math.radians(25.0)
    T_bc = synth.look_at(eye, eye + [0.0, -math.cos(pitch), -math.sin(pitch)])
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
    chk = verify_support(dets, depth, intr, T_base_camera=T_bc, box_size=size)
    assert not any("rays" in why for _, why in chk.rejected), [why for _, why in chk.rejected]
    cents = [T[:3, 3] for T, _, _ in stack]
    front = [c for c in cents if c[1] > max(cc[1] for cc in cents) - 0.01]
    got = [d.T[:3, 3] for d in chk.kept]
    for c in front:
        assert min(np.linalg.norm(g - c) for g in got) < 0.02, f"carton at {np.round(c, 3)} not found"
    for g in got:
        assert min(np.linalg.norm(g - c) for c in cents) < 0.02, f"false box at {np.round(g, 3)}"


@pytest.mark.parametrize("seed,view", [(0, "front_long"), (4, "front_short")])
def test_no_box_on_an_empty_pallet_given_as_a_cloud(synth, seed, view, tmp_path):
    """The same empty pallets as camera-frame clouds through the command line (``--cloud`` with
    and without ``--cam-to-base``): the support check runs on the cloud's own camera rays, so the
    see-through test holds for clouds as for depth images."""
    import contextlib
    import io
    import json

    import open3d as o3d

    from cellctl import cli
    from cellctl.frame import depth_to_points

    depth, intr, T_bc = _empty_scene(synth, seed, view)
    P = depth_to_points(depth, intr).astype(np.float64)
    P = P[P[:, 2] > 0]
    ply = tmp_path / "empty.ply"
    o3d.io.write_point_cloud(str(ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)))
    extr = tmp_path / "extr.json"
    extr.write_text(json.dumps({"T_base_camera": T_bc.tolist()}))
    for size in SIZES:
        for pose in ([], ["--cam-to-base", str(extr)]):
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                rc = cli.main(["detect-boxes", "--cloud", str(ply), "--box-size", *map(str, size), *pose, "--json"])
            assert rc == 0
            assert json.loads(buf.getvalue())["boxes"] == [], (size, pose)
