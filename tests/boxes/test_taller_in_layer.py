"""A taller carton in a top layer of flat requested cartons is not reported (support check "step").

Outside audit (fresh gen.py scenes, wrongsize class): cartons 6-12 cm taller than the requested
0.12 m stood among requested ones and were reported, their centre a few cm high: beside them the
tops of the requested neighbours lie 6-10 cm lower ("unclear" before), and their outer sides'
drops fit a hidden stack or a pallet ("consistent") by the 3 cm tolerance. Two requested boxes
side by side on one stacking surface cannot differ in height by less than H; those sides now
count against the box with its floating sides."""
import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support
from conftest import stack_meshes

SIZE = (0.5, 0.3, 0.12)


def _scene(synth, seed, dh):
    """Two layers of flat cartons on a pallet, one top-layer carton dh taller; overhead VGA view."""
    rng = np.random.default_rng(seed)
    stack = synth.make_stack(rng, SIZE, layers=2, interlock=False, gap=0.004)
    top = max(T[2, 3] for T, _, _ in stack)
    tops = [i for i, (T, _, _) in enumerate(stack) if T[2, 3] > top - 0.01]
    k = tops[int(rng.integers(len(tops)))]
    T = stack[k][0].copy()
    T[2, 3] += dh / 2
    stack[k] = (T, (SIZE[0], SIZE[1], SIZE[2] + dh), False)
    meshes = stack_meshes(synth, stack)
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    eye = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(2.0, 2.6)])
    T_bc = synth.look_at(eye, np.array([0.0, 0.0, 0.3]), up=(0, 1, 0))
    depth, _, _, _ = synth.render(meshes, T_bc, intr)
    depth = synth.tof_noise(depth, rng)
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    kept = verify_support(dets, depth, intr, T_base_camera=T_bc, box_size=SIZE).kept
    return stack, top, [d.T[:3, 3] for d in kept]


@pytest.mark.parametrize("seed,dh", [(0, 0.075), (1, 0.089), (3, 0.068)])
def test_taller_carton_among_flat_ones_not_reported(synth, seed, dh):
    stack, top, got = _scene(synth, seed, dh)
    # the requested cartons of the top layer (seen whole from above) are all found ...
    for Tb, _, req in stack:
        if req and Tb[2, 3] > top - 0.01:
            assert min((np.linalg.norm(g - Tb[:3, 3]) for g in got), default=np.inf) < 0.02, \
                f"requested carton at {np.round(Tb[:3, 3], 3)} not found"
    # ... and every reported box is a requested carton: the taller one is not among them
    req_c = [Tb[:3, 3] for Tb, _, req in stack if req]
    for g in got:
        assert min(np.linalg.norm(g - c) for c in req_c) < 0.02, f"false box at {np.round(g, 3)}"


@pytest.mark.parametrize("seed,dh", [(0, -0.05), (4, -0.045)])
def test_requested_cartons_beside_a_shorter_one_kept(synth, seed, dh):
    """The requested cartons around a shorter one drop onto its top by less than H: the step tells
    against the shorter carton's detection (alone at its height), never against theirs."""
    stack, top, got = _scene(synth, seed, dh)
    for Tb, _, req in stack:
        if req and Tb[2, 3] > top - 0.01:
            assert min((np.linalg.norm(g - Tb[:3, 3]) for g in got), default=np.inf) < 0.02, \
                f"requested carton at {np.round(Tb[:3, 3], 3)} not found"
