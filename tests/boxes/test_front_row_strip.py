"""Front view of an interlocked stack: the lower layer shows its length faces and stands 2.5 cm
proud of the upper layer, a row of four width faces. When the greedy tiling put a length face
across two of the width faces, it left a strip of the upper row, seen from its lower to its upper
edge, unexplained; the lower layer standing in front along the strip's lower edge excused it as
"an occluded box", so the length face was kept (a false box) and two width faces were missed.
Such a strip (seen over the face's whole height, nothing in front of it along the row) now has
the wall tiled with each face kind alone; the width faces alone explain the whole row."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes


def _stack(synth, seed, gap, yaw_deg, size=(0.35, 0.25, 0.18), proud=0.025):
    rng = np.random.default_rng(seed)
    L, W, H = size
    ya = math.radians(yaw_deg + rng.uniform(-1, 1))
    Rz = np.array([[math.cos(ya), -math.sin(ya), 0], [math.sin(ya), math.cos(ya), 0], [0, 0, 1]])
    turn = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    boxes = []
    for i in range(3):                          # lower layer: 3 x 3, length faces to the front
        for j in range(3):
            boxes.append((np.eye(3), ((i - 1) * (L + gap), (j - 1) * (W + gap), 0.144 + H / 2)))
    upper = []
    for i in range(4):                          # upper layer: 4 x 2 turned, width faces to the front
        for j in range(2):
            y = (j - 0.5) * (L + gap) + 1.5 * W + gap - (L + gap / 2) + proud
            upper.append(len(boxes))
            boxes.append((turn, ((i - 1.5) * (W + gap), y, 0.144 + 1.5 * H)))
    Ts = []
    for Rb, c in boxes:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rz @ Rb, Rz @ np.array(c)
        Ts.append(T)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(size, T) for T in Ts]
    top = 0.144 + 2 * H
    eye = np.array((rng.uniform(-0.35, 0.35), -1.9 + rng.uniform(-0.1, 0.1), top + rng.uniform(0.08, 0.16)))
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    T_bc = synth.look_at(eye, (0.0, 0.0, 0.144 + H))
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    # the front row of the upper layer (the one the camera sees)
    front = [Ts[k] for k in upper[0::2]]
    return depth, intr, size, T_bc, front, 0.144 + H


@pytest.mark.parametrize("seed,gap,yaw", [(19, 0.008, -4.0), (37, 0.002, 0.0), (43, 0.008, 4.0)])
def test_upper_row_of_width_faces(synth, seed, gap, yaw):
    depth, intr, size, T_bc, front, z_split = _stack(synth, seed, gap, yaw)
    dets = [d for d in detect_boxes(depth, intr, size, T_base_camera=T_bc) if d.T[2, 3] > z_split + 0.05]
    hits = set()
    for d in dets:
        err = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for T in front]
        k = int(np.argmin(err))
        # the same orientation as the carton (box x along its length edge, modulo 180 deg)
        turned = math.degrees(math.acos(min(1.0, abs(float(d.T[:3, 0] @ front[k][:3, 0]))))) > 10
        assert err[k] < 0.06 and not turned, (np.round(d.T[:3, 3], 3).tolist(), round(err[k], 3))
        hits.add(k)
    assert len(hits) == len(front) == len(dets)
