"""Round 19: a carton of the requested face but less depth, seen from the front with its side
face in view (the camera beside the row's end) and its top not (camera level with the stack top).

Its front face measures as requested and no top is seen behind it, so nothing told its depth:
it was reported as a requested box reaching a few cm into the row behind (bench seed 3 scene
19, fresh fwrongf x717 and x729). The side face seen beside it ends at the carton's true depth,
a gap follows, and the carton behind resumes: ``boxes._side_depth_error`` refuses a face whose
seen side runs short of the box depth into such a gap. With the carton of the requested depth in
the same place its side runs the whole depth and it is found."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support

SIZE = (0.4, 0.3, 0.25)


def _scene(synth, seed, depth_frac, cam_dx, cam_dz):
    """Two layers of 3 x 2 SIZE cartons (length along x, 4 mm apart) on a EUR pallet; the top
    layer's front-row carton at the right end is ``depth_frac`` of the requested depth deep, its
    front flush with the row. Camera 2 m in front, ``cam_dx`` right of the pallet's centre,
    ``cam_dz`` above the stack top."""
    rng = np.random.default_rng(seed)
    L, W, H = SIZE
    g = 0.004
    boxes = []
    for layer in (0, 1):
        for i in range(3):
            for j in range(2):
                d = W * depth_frac if (layer == 1 and i == 2 and j == 0) else W
                y_front = -(W + g / 2)              # front row's front face
                y = y_front + d / 2 if j == 0 else g / 2 + W / 2
                T = np.eye(4)
                yaw = math.radians(rng.uniform(-0.5, 0.5))
                T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
                T[:3, 3] = ((i - 1) * (L + g), y, 0.144 + H / 2 + layer * H)
                boxes.append((T, (L, d, H), d == W, j == 0))
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _, _ in boxes]
    intr = Intrinsics(640, 480, 575.0, 575.0, 319.5, 239.5)
    top = 0.144 + 2 * H
    T_bc = synth.look_at((cam_dx, -2.0, top + cam_dz), (cam_dx * 0.5, 0.0, 0.35))
    depth, *_ = synth.render(meshes, T_bc, intr)
    return synth.tof_noise(depth, rng), intr, T_bc, boxes


def _match(dets, boxes):
    """(indices of the front-row cartons found, detections matching no requested carton)."""
    found, false = set(), 0
    for d in dets:
        best = None
        for k, (T, _, _, _) in enumerate(boxes):
            dc = np.linalg.norm(d.T[:3, 3] - T[:3, 3])
            if dc < 0.03 and abs(d.T[:3, 0] @ T[:3, 0]) > math.cos(math.radians(10)):
                if best is None or dc < best[0]:
                    best = (dc, k)
        if best is None or not boxes[best[1]][2] or best[1] in found:
            false += 1
        else:
            found.add(best[1])
    return found, false


def _run(synth, seed, depth_frac, cam_dx, cam_dz):
    depth, intr, T_bc, boxes = _scene(synth, seed, depth_frac, cam_dx, cam_dz)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    dets = verify_support(dets, depth=depth, intr=intr, T_base_camera=T_bc, box_size=SIZE).kept
    found, false = _match(dets, boxes)
    front = {k for k, (_, _, req, fr) in enumerate(boxes) if req and fr}
    return found, false, front


@pytest.mark.parametrize("seed,cam_dx,cam_dz", [(1, 1.0, 0.0), (2, 0.9, -0.03), (3, 1.1, 0.01)])
def test_shallower_carton_with_its_side_seen_not_reported(synth, seed, cam_dx, cam_dz):
    found, false, front = _run(synth, seed, 0.8, cam_dx, cam_dz)
    assert false == 0, f"{false} false boxes (the shallower carton reported as requested)"
    assert front <= found, f"front-row cartons missed: {sorted(front - found)}"


@pytest.mark.parametrize("seed,cam_dx,cam_dz", [(1, 1.0, 0.0), (3, 1.1, 0.01)])
def test_requested_carton_with_its_side_seen_found(synth, seed, cam_dx, cam_dz):
    found, false, front = _run(synth, seed, 1.0, cam_dx, cam_dz)
    assert false == 0
    assert front <= found, f"front-row cartons missed: {sorted(front - found)}"
