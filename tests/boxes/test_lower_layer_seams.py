"""Round 18: lower-layer tops seen through a window of a partial layer above, far overhead camera.

The window is bounded on every side by the feet of the boxes above (occlusion edges bound nothing
for oblong cartons), so only the seams between the lower cartons can fix where their tops lie. At
3 m a gap of 3-4 mm is narrower than a pixel: the seam is a dotted line one raster cell wide,
which filled at most half of a side's band and bounded no side. Counted as a line along the side
(``boxes._LINE_FRAC``) it does. Before the change none of the lower tops of the first scene below
were found, one of two in the second and none of two in the third (audit scenes interlock_1088,
top_straight_1027, square_1127 are this class)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support


def _scene(synth, seed, size, nx, ny, gap, window, dist, tilt):
    """Two layers of ``nx`` x ``ny`` cartons in columns on a EUR pallet, the upper layer without
    the cartons at ``window``; camera ``dist`` above the top, ``tilt`` deg off straight down."""
    rng = np.random.default_rng(seed)
    L, W, H = size
    boxes = []
    for layer in (0, 1):
        z = 0.144 + H / 2 + layer * H
        for i in range(nx):
            for j in range(ny):
                if layer == 1 and (i, j) in window:
                    continue
                T = np.eye(4)
                yaw = math.radians(rng.uniform(-0.5, 0.5))
                T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
                T[:3, 3] = ((i - (nx - 1) / 2) * (L + gap) + rng.uniform(-0.001, 0.001),
                            (j - (ny - 1) / 2) * (W + gap) + rng.uniform(-0.001, 0.001), z)
                boxes.append((T, layer, (i, j)))
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(size, T) for T, _, _ in boxes]
    intr = Intrinsics(640, 480, 575.0, 575.0, 319.5, 239.5)
    top = 0.144 + 2 * H
    a, ph = math.radians(tilt), rng.uniform(0, 2 * math.pi)
    eye = (dist * math.sin(a) * math.cos(ph), dist * math.sin(a) * math.sin(ph), top + dist * math.cos(a))
    T_bc = synth.look_at(eye, (0.0, 0.0, top))
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    return synth.tof_noise(depth, rng), intr, T_bc, boxes


def _match(dets, boxes, size):
    """(indices of the true boxes found, detections matching none): centre within half the
    smaller footprint side, x axis within 10 deg (mod 180)."""
    found, false = set(), 0
    for d in dets:
        best = None
        for k, (T, _, _) in enumerate(boxes):
            dc = np.linalg.norm(d.T[:3, 3] - T[:3, 3])
            if dc < 0.5 * min(size[:2]) and abs(d.T[:3, 0] @ T[:3, 0]) > math.cos(math.radians(10)):
                if best is None or dc < best[0]:
                    best = (dc, k)
        if best is None or best[1] in found:
            false += 1
        else:
            found.add(best[1])
    return found, false


@pytest.mark.parametrize("seed,size,nx,ny,gap,window,tilt", [
    (3, (0.3, 0.2, 0.2), 4, 4, 0.004, ((1, 1), (2, 1), (1, 2), (2, 2)), 0.0),
    (1, (0.4, 0.3, 0.25), 3, 3, 0.004, ((1, 1), (1, 2)), 4.0),
    (3, (0.3, 0.3, 0.3), 4, 3, 0.003, ((1, 1), (2, 1)), 0.0),
])
def test_lower_tops_in_a_window_bounded_by_seams(synth, seed, size, nx, ny, gap, window, tilt):
    depth, intr, T_bc, boxes = _scene(synth, seed, size, nx, ny, gap, window, 3.0, tilt)
    dets = detect_boxes(depth, intr, size, T_base_camera=T_bc)
    dets = verify_support(dets, depth=depth, intr=intr, T_base_camera=T_bc, box_size=size).kept
    found, false = _match(dets, boxes, size)
    lower = {k for k, (_, layer, ij) in enumerate(boxes) if layer == 0 and ij in window}
    upper = {k for k, (_, layer, _) in enumerate(boxes) if layer == 1}
    assert lower <= found, f"lower tops in the window {sorted(lower)}, found {sorted(found & lower)}"
    assert upper <= found
    assert false == 0
