"""Front views of rows that both face kinds fill: 0.3 x 0.2 x 0.2 m cartons standing with their
0.2 x 0.2 end faces to the camera, a row of six (1.2 m = 6 x 0.2 = 4 x 0.3 m) on a row of five
(1.0 m, which a mix of 0.2 and 0.3 m faces also fills). The greedy tiling laid 0.3 m faces
there, each box reported turned 90 deg and a face off (outside audit, front_1257: 2 of 11
front faces found, 4 false boxes). The steps between the cartons' face planes at the true cuts
decide: the other tiling's cuts explain the row's depth profile and the tiling's own add
nothing to them (``boxes._other_cuts_nested``)."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from conftest import assert_nothing_false

SIZE = (0.3, 0.2, 0.2)


def _turned_rows(synth, rng, gap):
    """Two layers, three rows deep (0.9 m: the pallet's deck is covered), every carton's length
    along y (towards the camera)."""
    L, W, H = SIZE
    out, gaps = [], []
    z = synth.PALLET[2]
    for n in (5, 6):
        for ry in (-1, 0, 1):
            for i in range(n):
                x = (i - (n - 1) / 2) * (W + gap) + rng.uniform(-0.002, 0.002)
                y = ry * (L + gap) + rng.uniform(-0.002, 0.002)
                T = np.eye(4)
                T[:3, :3] = Rotation.from_euler("z", math.pi / 2 + math.radians(rng.uniform(-1, 1))).as_matrix()
                T[:3, 3] = [x, y, z + H / 2]
                out.append((T, SIZE, True))
                gaps.append(gap)
        z += H
    synth.separate(out, gaps)
    return out


@pytest.mark.parametrize("seed,gap,dist,height,pitch", [
    (11, 0.0, 2.45, 0.99, 7.6),
    (24, 0.002, 2.2067, 1.0481, 13.1953),
    (39, 0.002, 2.3845, 1.1216, 12.3329),
])
def test_front_row_of_end_faces_not_turned(synth, seed, gap, dist, height, pitch):
    rng = np.random.default_rng(seed)
    stack = _turned_rows(synth, rng, gap)
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((12.0, 12.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in stack]
    intr = Intrinsics(640, 480, 571.0, 571.0, 319.5, 239.5)
    front = min(T[1, 3] for T, _, _ in stack) - SIZE[0] / 2
    eye = np.array([0.02, front - dist, height])
    look = np.array([0.0, math.cos(math.radians(pitch)), -math.sin(math.radians(pitch))])
    T_bc = synth.look_at(eye, eye + look)
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    front_row = [T for T, _, _ in stack if T[1, 3] < -SIZE[0] / 2]
    for T in front_row:
        errs = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for d in dets]
        k = int(np.argmin(errs)) if errs else -1
        assert k >= 0 and errs[k] < 0.03, (
            f"front-row box at {np.round(T[:3, 3], 3)} not found ({min(errs, default=np.inf):.3f} m)")
        # not turned: x along the carton's length (mod 180 deg)
        assert abs(float(dets[k].T[:3, 0] @ T[:3, 0])) > math.cos(math.radians(10.0))
    # nothing false: every detection is one of the cartons (within 3 cm), none twice
    assert_nothing_false(dets, stack, 0.03)
