"""Oblique overhead views (camera 40 deg off vertical, ToF noise): depth images and unorganized clouds."""
import numpy as np
import pytest

from cellctl.frame import Intrinsics, depth_to_points
from cellctl.vision.boxes import detect_boxes, detect_boxes_in_cloud

SIZE = (0.45, 0.35, 0.30)


@pytest.fixture(scope="module")
def oblique(synth):
    """Two layers of 2 x 2 cartons on a EUR pallet, camera 1.7 m off-axis at 2.2 m height (VGA, 70 deg)."""
    rng = np.random.default_rng(5)
    stack = synth.make_stack(rng, SIZE, layers=2, interlock=False, gap=0.004)
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.01],
                                                           [0, 0, 0, 1.0]]))]
    meshes += synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in stack]
    intr = Intrinsics(640, 480, 457.0, 457.0, 319.5, 239.5)          # 70 deg horizontal field
    T_bc = synth.look_at((1.4, -1.0, 2.2), (0.0, 0.0, 0.3))
    depth, *_ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    top = max(T[2, 3] for T, _, _ in stack)
    tops = [T for T, _, _ in stack if T[2, 3] > top - 0.01]     # the upper layer, fully seen
    return depth, intr, T_bc, tops


def _errors(centres, tops):
    """Distance (m) from each upper-layer box centre to the nearest detected centre (base frame)."""
    errs = []
    for T in tops:
        e = [np.linalg.norm(c - T[:3, 3]) for c in centres]
        errs.append(min(e) if e else np.inf)
    return np.array(errs)


def test_oblique_cloud_in_camera_frame_with_pose(oblique):
    """Audit B4: an unorganized camera-frame cloud from an oblique camera (metres of floor, far
    beyond the pallet) gave no box; the virtual top-down camera must keep the cloud in range."""
    depth, intr, T_bc, tops = oblique
    P = depth_to_points(depth, intr).astype(np.float64)
    dets = detect_boxes_in_cloud(P, SIZE, T_base_cloud=T_bc)
    err = _errors([d.T[:3, 3] for d in dets], tops)
    assert np.all(err < 0.015), err
    assert len(dets) <= len(tops) + 4          # the lower layer is hidden except its border


def test_oblique_cloud_in_camera_frame_without_pose(oblique):
    """A camera-frame cloud without a pose is rendered from its own viewpoint at its own angular
    pitch (it was rendered at half the resolution and gave no box from an oblique camera)."""
    depth, intr, T_bc, tops = oblique
    P = depth_to_points(depth, intr).astype(np.float64)
    dets = detect_boxes_in_cloud(P, SIZE)
    assert all(d.frame == "camera" for d in dets)
    err = _errors([(T_bc @ d.T)[:3, 3] for d in dets], tops)
    assert np.all(err < 0.015), err


def test_front_view_cloud_with_pose_keeps_front_faces(synth):
    """--cloud with --cam-to-base from a camera in front of the stack: the camera-frame cloud is
    rendered from its own camera, not from above (which sees no front face: it found none)."""
    rng = np.random.default_rng(9)
    sc = synth.make_scene(rng, kind="stack", view="front")
    P = depth_to_points(sc.depth, sc.intr).astype(np.float64)
    P = P[P[:, 2] > 0]
    dets = detect_boxes_in_cloud(P, sc.box_size, T_base_cloud=sc.T_base_camera)
    ref = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    required = [b for b in sc.boxes if b.visible >= 0.6]
    assert len(ref) >= len(required) > 0
    err = _errors([d.T[:3, 3] for d in dets], [e.T for e in ref])
    assert np.all(err < 0.01), err


def test_oblique_depth_without_pose(oblique):
    """A depth image from the oblique camera without its pose: "up" is the most supported
    camera-facing normal direction (tops and floor), not the box sides that face the camera
    nearly straight on (it found no box)."""
    depth, intr, T_bc, tops = oblique
    dets = detect_boxes(depth, intr, SIZE)
    assert all(d.frame == "camera" for d in dets)
    err = _errors([(T_bc @ d.T)[:3, 3] for d in dets], tops)
    assert np.all(err < 0.015), err
    assert len(dets) <= len(tops) + 4


def test_back_projected_cloud_is_put_back_on_its_pixel_grid(oblique):
    """An unorganized cloud that is a back-projected depth image (points shuffled) gets its
    camera's pixel grid back and gives the depth image's own detections; the same cloud moved off
    the grid (0.3 px jitter) is rendered instead and still finds the tops."""
    depth, intr, T_bc, tops = oblique
    P = depth_to_points(depth, intr).astype(np.float64)
    P = P[P[:, 2] > 0]
    P = P[np.random.default_rng(0).permutation(len(P))]
    ref = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    dets = detect_boxes_in_cloud(P, SIZE, T_base_cloud=T_bc)
    assert len(dets) == len(ref) > 0
    for d in dets:
        assert min(np.abs(d.T - e.T).max() for e in ref) < 1e-5
    J = P.copy()
    J[:, :2] += np.random.default_rng(1).normal(0, 0.3 / intr.fx, (len(J), 2)) * J[:, 2:3]
    jit = detect_boxes_in_cloud(J, SIZE, T_base_cloud=T_bc)
    err = _errors([d.T[:3, 3] for d in jit], tops)
    assert np.all(err < 0.015), err


@pytest.mark.parametrize("w,h,f", [(640, 480, 457.0), (2048, 1536, 1800.0)])
def test_pixel_grid_recovered_at_any_resolution(w, h, f):
    """The pixel grid of a back-projected depth image (float32 points, 20 % invalid pixels, fx !=
    fy) is recovered exactly also for a 2048-column camera, whose columns lie closer than the
    first clustering threshold (5e-4 of the span) and were merged: no grid, rendered instead."""
    from cellctl.vision.boxes import _pixel_grid_image

    rng = np.random.default_rng(0)
    intr = Intrinsics(w, h, f, f * 1.01, w / 2 - 0.3, h / 2 + 0.7)
    z = (1.5 + 0.3 * rng.random((h, w))).astype(np.float32)
    z[rng.random((h, w)) < 0.2] = 0
    z[0, 0] = z[-1, -1] = 1.6                  # the corners valid: the image spans the whole grid
    P = depth_to_points(z, intr).astype(np.float32).astype(np.float64)
    grid = _pixel_grid_image(P[P[:, 2] > 0])
    assert grid is not None
    depth, got = grid
    assert (got.width, got.height) == (w, h)
    assert abs(got.fx - intr.fx) < 1e-3 and abs(got.fy - intr.fy) < 1e-3
    assert abs(got.cx - intr.cx) < 1e-3 and abs(got.cy - intr.cy) < 1e-3
    assert np.array_equal(depth, z)
