"""Overhead views without a camera pose: the support check's stack prior (a layer with no side seen
stands a whole number of box heights above the floor or a pallet) also holds in the camera frame."""
import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support

SIZE = (0.6, 0.4, 0.3)


@pytest.mark.parametrize("seed", [3, 8])
def test_taller_carton_of_the_footprint_refused_without_pose(synth, seed):
    """A carton of the requested footprint but 0.12 m taller in the top layer, seen from above
    with no camera pose: it is not reported (it was, without a pose), the requested ones are."""
    rng = np.random.default_rng(seed)
    stack = synth.make_stack(rng, SIZE, layers=2, interlock=False, gap=0.005)
    top = max(T[2, 3] for T, _, _ in stack)
    i = [k for k, (T, _, _) in enumerate(stack) if T[2, 3] > top - 0.01][int(rng.integers(4))]
    T = stack[i][0].copy()
    T[2, 3] += 0.06                                            # 0.42 m high, on the same layer
    stack[i] = (T, (0.6, 0.4, 0.42), False)
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.01],
                                                           [0, 0, 0, 1.0]]))]
    meshes += synth._pallet_meshes(np.eye(4))
    meshes += [synth._box_mesh(sz, T) for T, sz, _ in stack]
    intr = Intrinsics(640, 480, 457.0, 457.0, 319.5, 239.5)
    T_bc = synth.look_at((0.35, -0.25, 2.9), (0.0, 0.0, 0.3))
    depth, *_ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    dets = detect_boxes(depth, intr, SIZE)                                 # camera frame
    kept = verify_support(dets, depth, intr, box_size=SIZE).kept
    centres = [(T_bc @ d.T)[:3, 3] for d in kept]
    wrong = [T[:3, 3] for T, sz, req in stack if not req]
    for c in wrong:
        assert all(np.linalg.norm(c[:2] - k[:2]) > 0.15 for k in centres), "taller carton reported"
    tops = [T[:3, 3] for T, sz, req in stack if req and T[2, 3] > top - 0.01]
    found = sum(any(np.linalg.norm(t - k) < 0.015 for k in centres) for t in tops)
    assert found >= len(tops) - 1 and found >= 1
