"""Front views from above the stack: the tops of the rows behind the front row are seen 62-70 deg
off their normal. There the depth rises by 2-3 pixel footprints per image row, so the 3 x 3
depth range of a flat top exceeded the depth-step threshold (12 mm, 4 sigma) and nearly every
top pixel was taken for a step: no seed, no top layer, the back rows missed (outside audit,
front_1251: 4 of 4 back-row tops; front_1265, front_1271 the same). The step test now allows
for the slope of a top face seen that obliquely (``boxes._steps_for``)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from conftest import assert_nothing_false, stack_meshes


def _top_angle(T_bc, T_box, size):
    """Angle (deg) between the ray to the top's centre and the top's normal (base frame)."""
    c = T_box[:3, 3] + np.array([0.0, 0.0, size[2] / 2])
    r = c - T_bc[:3, 3]
    return math.degrees(math.acos(abs(r[2]) / np.linalg.norm(r)))


@pytest.mark.parametrize("seed,size,side,dist,height,pitch", [
    (5, (0.3, 0.3, 0.3), "y", 1.6, 1.56, 25.0),
    (7, (0.4, 0.3, 0.25), "y", 1.7, 1.6, 24.0),
    (9, (0.4, 0.3, 0.25), "x", 2.1, 1.64, 23.0),
])
def test_back_row_tops_seen_obliquely_are_found(synth, seed, size, side, dist, height, pitch):
    rng = np.random.default_rng(seed)
    stack = synth.make_stack(rng, size, layers=2, interlock=False, gap=0.0)
    meshes = stack_meshes(synth, stack)
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    ax = 1 if side == "y" else 0
    front = min(T[ax, 3] for T, _, _ in stack) - (size[1] if side == "y" else size[0]) / 2
    eye = np.array([0.03, 0.03, height])
    eye[ax] = front - dist
    look = np.zeros(3)
    look[ax] = math.cos(math.radians(pitch))
    look[2] = -math.sin(math.radians(pitch))
    T_bc = synth.look_at(eye, eye + look)
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    top = max(T[2, 3] for T, _, _ in stack)
    front_row = min(T[ax, 3] for T, _, _ in stack) + 0.01
    # top layer, behind the front row (front face hidden), top seen within 70 deg of its normal
    back = [T for T, sz, _ in stack if T[2, 3] > top - 0.01 and T[ax, 3] > front_row
            and _top_angle(T_bc, T, size) < 70.0]
    assert back, "scene has no back-row top seen within 70 deg"
    dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
    for T in back:
        errs = [np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for d in dets]
        k = int(np.argmin(errs)) if errs else -1
        assert k >= 0 and errs[k] < 0.04, (
            f"back-row box at {np.round(T[:3, 3], 3)} (top seen {_top_angle(T_bc, T, size):.1f} deg off) "
            f"not found ({min(errs, default=np.inf):.3f} m)")
        # not turned: x along the carton's length (mod 180 deg; square cartons mod 90 deg)
        c = abs(float(dets[k].T[:3, 0] @ T[:3, 0]))
        if abs(size[0] - size[1]) < 1e-9:
            c = max(c, abs(float(dets[k].T[:3, 0] @ T[:3, 1])))
        assert c > math.cos(math.radians(10.0))
    # nothing false: every detection is one of the cartons (within 4 cm), none twice
    assert_nothing_false(dets, stack, 0.04)
