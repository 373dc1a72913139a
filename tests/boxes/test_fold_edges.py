"""Overhead camera tilted 30 deg towards a layer: the boxes of the row nearer the camera show their
side face below the near edge of the top (a fold edge); their far edges end at an occluding edge,
where the last returns of the top are lost to mixed pixels and the chamfer. The centre of a box
whose near edge is a fold bounded by free space is fixed by that edge, measured on the side face's
returns, and the box size (before, the two edges' opposite errors put the centre 2.4-3.4 mm
towards the camera on average)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from test_audit_grooves import _chamfered_box


def _layer(synth, seed, size=(0.4, 0.3, 0.25), nx=3, ny=2, gap=0.004, tilt=30.0, h=2.2, chamfer=0.003):
    import open3d as o3d

    rng = np.random.default_rng(seed)
    L, W, H = size
    boxes = []
    for i in range(nx):
        for j in range(ny):
            T = np.eye(4)
            T[:3, 3] = ((i - (nx - 1) / 2) * (L + gap), (j - (ny - 1) / 2) * (W + gap), 0.144 + H / 2)
            boxes.append(T)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [_chamfered_box(o3d, size, T, chamfer) for T in boxes]
    top = 0.144 + H
    az, a = rng.uniform(0, 2 * math.pi), math.radians(tilt)
    eye = np.array((h * math.sin(a) * math.cos(az), h * math.sin(a) * math.sin(az), top + h * math.cos(a)))
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    T_bc = synth.look_at(eye, (0.0, 0.0, top))
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    # mixed pixels on a quarter of the returns beside a depth step
    depth = synth.tof_noise(depth, rng, flying=1.0)
    return depth, intr, size, T_bc, boxes, eye


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_centre_from_the_fold_edge(synth, seed):
    depth, intr, size, T_bc, boxes, eye = _layer(synth, seed)
    dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
    assert len(dets) == len(boxes)
    err = {}
    for d in dets:
        dist = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for T in boxes]
        k = int(np.argmin(dist))
        assert k not in err
        err[k] = dist[k]
    # the row nearer the camera (its side faces seen): centres within 2.3 mm on average (the far
    # row's centres rest on occluding edges alone: not asserted here)
    hd = [np.linalg.norm(T[:2, 3] - eye[:2]) for T in boxes]
    near = [k for k in range(len(boxes)) if hd[k] < np.median(hd)]
    shown = {k: round(err[k] * 1000, 1) for k in near}
    assert np.mean([err[k] for k in near]) < 0.0023, shown
