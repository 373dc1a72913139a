"""Round 19: one narrower carton (and a shorter one) in a seamless layer of requested cartons,
far overhead camera turned about its axis (audit wrongsize_1197 is this class).

At 2-2.6 m a gap of 3-5 mm between touching cartons is a dotted line of free cells, so the layer
is one seamless region and the narrower carton's unexplained area refused the tiling. Of the two
ways to keep the faces clear of that patch (``boxes._refuse_by_carton_region``: the cut along
the seams, or the faces whose place seen edges fix, ``_anchored_away_from``), the anchoring ran
only when the cut kept none, and dotted seams did not anchor. Now whichever keeps more faces is
taken, and dotted seam lines on both sides of a face fix it along that axis. Before the change
4-6 of the 14-15 requested tops of each scene below were found."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support

SIZE = (0.3, 0.2, 0.2)


def _scene(synth, seed, narrow, shorter, gap, cam_h, rot):
    """A 4 x 4 layer of SIZE cartons in columns on a EUR pallet, ``gap`` apart; the carton at
    ``narrow`` is 0.138 m wide, the one at ``shorter`` 0.126 m high; camera ``cam_h`` above the
    top, looking straight down, its image turned ``rot`` deg against the layer."""
    rng = np.random.default_rng(seed)
    L, W, H = SIZE
    boxes = []
    for i in range(4):
        for j in range(4):
            sz = SIZE
            if (i, j) == narrow:
                sz = (L, 0.138, H)
            if (i, j) == shorter:
                sz = (L, W, 0.126)
            T = np.eye(4)
            yaw = math.radians(rng.uniform(-0.5, 0.5))
            T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            T[:3, 3] = ((i - 1.5) * (L + gap) + rng.uniform(-0.002, 0.002),
                        (j - 1.5) * (W + gap) + rng.uniform(-0.002, 0.002), 0.144 + sz[2] / 2)
            boxes.append((T, sz, sz == SIZE))
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in boxes]
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    a = math.radians(rot)
    eye = (rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.344 + cam_h)
    T_bc = synth.look_at(eye, (0.0, 0.0, 0.344), up=(math.sin(a), math.cos(a), 0.0))
    depth, *_ = synth.render(meshes, T_bc, intr)
    return synth.tof_noise(depth, rng), intr, T_bc, boxes


def _match(dets, boxes):
    """(indices of the requested cartons found, detections matching none of them): centre within
    10 cm of a carton's, x axis within 10 deg (mod 180); a detection on a wrong-size carton is false."""
    found, false = set(), 0
    for d in dets:
        best = None
        for k, (T, _, _) in enumerate(boxes):
            dc = np.linalg.norm(d.T[:2, 3] - T[:2, 3])
            if dc < 0.1 and abs(d.T[:3, 0] @ T[:3, 0]) > math.cos(math.radians(10)):
                if best is None or dc < best[0]:
                    best = (dc, k)
        if best is None or not boxes[best[1]][2] or best[1] in found:
            false += 1
        else:
            found.add(best[1])
    return found, false


@pytest.mark.parametrize("seed,narrow,shorter,gap,cam_h,rot", [
    (2, (2, 1), (0, 3), 0.0045, 2.23, 30.0),
    (5, (1, 1), None, 0.0049, 2.17, 57.0),
    (10, (2, 1), (0, 2), 0.0048, 2.59, 76.0),
])
def test_faces_clear_of_a_narrower_carton_kept(synth, seed, narrow, shorter, gap, cam_h, rot):
    depth, intr, T_bc, boxes = _scene(synth, seed, narrow, shorter, gap, cam_h, rot)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    dets = verify_support(dets, depth=depth, intr=intr, T_base_camera=T_bc, box_size=SIZE).kept
    found, false = _match(dets, boxes)
    requested = sum(1 for _, _, req in boxes if req)
    assert false == 0, f"{false} false boxes (a wrong-size carton reported, or a requested one misplaced)"
    # the cartons whose place the layer's outer edges or the seams fix (not every one is)
    assert len(found) >= 0.6 * requested, f"{len(found)} of {requested} requested tops found"
