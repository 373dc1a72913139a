"""Outside audit, round 15: one carton of another size in a layer of requested cartons standing
a few mm apart (gaps seen only every few pixels, so the layer is one seamless region). The odd
carton's unexplained area refused the whole region. Now a single compact unexplained patch no
bigger than a face refuses only the faces near it; faces clear of it whose place the layer's
outer edges (or seams) fix along both axes stay (``boxes._anchored_away_from``). A layer of
cartons all of another size leaves a strip beside many faces and still gives nothing."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes

SIZE = (0.3, 0.2, 0.2)


def _scene(synth, rng, gap, odd, odd_size, cam_h):
    L, W, H = SIZE
    nx, ny = 4, 4                                  # 4 x 0.3 along x, 4 x 0.2 along y
    boxes = []
    for i in range(nx):
        for j in range(ny):
            size = odd_size if (i, j) == odd else SIZE
            T = np.eye(4)
            yaw = math.radians(rng.uniform(-0.5, 0.5))
            T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            T[:3, 3] = ((i - (nx - 1) / 2) * (L + gap), (j - (ny - 1) / 2) * (W + gap), 0.144 + size[2] / 2)
            boxes.append((T, size, (i, j) != odd))
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in boxes]
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    T_bc = synth.look_at((0.02, -0.01, 0.344 + cam_h), (0.0, 0.0, 0.344))
    depth, *_ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    return depth, intr, T_bc, boxes


@pytest.mark.parametrize("seed,gap,odd,shrink,cam_h", [
    (54, 0.006, (1, 2), (0.1, 0.0, 0.0), 2.2),       # a shorter-footprint carton
])
def test_odd_carton_refuses_only_itself(synth, seed, gap, odd, shrink, cam_h):
    rng = np.random.default_rng(seed)
    odd_size = tuple(s - d for s, d in zip(SIZE, shrink))
    depth, intr, T_bc, boxes = _scene(synth, rng, gap, odd, odd_size, cam_h)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    req = [T for T, _, ok in boxes if ok]
    odd_T = next(T for T, _, ok in boxes if not ok)
    found = set()
    for d in dets:
        c = d.T[:3, 3]
        # never the odd carton, never a box off every requested carton
        assert np.linalg.norm(c[:2] - odd_T[:2, 3]) > 0.5 * min(SIZE[:2]), "the odd carton was reported"
        dist = [np.linalg.norm(c - T[:3, 3]) for T in req]
        k = int(np.argmin(dist))
        assert dist[k] < 0.01, f"false box at {np.round(c, 3)}"
        assert k not in found
        found.add(k)
    # the cartons not touching the odd one are all found (its neighbours may be refused with it)
    far = [k for k, T in enumerate(req)
           if abs(T[0, 3] - odd_T[0, 3]) > SIZE[0] + 0.05 or abs(T[1, 3] - odd_T[1, 3]) > SIZE[1] + 0.05]
    missing = [np.round(req[k][:3, 3], 2).tolist() for k in far if k not in found]
    assert not missing, f"missed {missing}"


@pytest.mark.parametrize("seed,gap,cam_h", [(61, 0.004, 2.1), (62, 0.006, 2.3)])
def test_layer_all_of_another_size_gives_nothing(synth, seed, gap, cam_h):
    """A layer whose cartons are all 1.25 times the requested length (each tiled by one face and a
    strip) is wrong everywhere: no part of it is reported."""
    L, W, H = SIZE
    big = (1.25 * L, W, H)
    rng = np.random.default_rng(seed)
    nx, ny = 3, 4
    meshes, floor = [], np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)] + synth._pallet_meshes(np.eye(4))
    for i in range(nx):
        for j in range(ny):
            T = np.eye(4)
            T[:3, 3] = ((i - (nx - 1) / 2) * (big[0] + gap), (j - (ny - 1) / 2) * (W + gap), 0.144 + H / 2)
            meshes.append(synth._box_mesh(big, T))
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    T_bc = synth.look_at((0.02, -0.01, 0.344 + cam_h), (0.0, 0.0, 0.344))
    depth, *_ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    assert not dets, f"{len(dets)} boxes reported on a layer of 1.25 L cartons"
