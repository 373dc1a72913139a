"""Outside audit, round 15: front views of a stack seen from a little above its top, where a ToF
camera loses most returns of the far top (grazing incidence). The 3 x 3 median made that stretch
no depth, the top seen behind each top-layer front face measured short of a whole number of box
depths, and every top-layer face was refused (audit scene front_1249: 4 of 4 missed); the run is
now continued over the raw returns (``boxes._top_runs_on_raw``)."""
import math

import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from conftest import stack_meshes

SIZE = (0.4, 0.3, 0.25)


def _grazing_dropouts(depth, normals, T_bc, intr, rng, cos_max=0.17, p=0.6):
    """Returns lost at grazing incidence (angle to the normal beyond acos(cos_max)), with probability p."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    d = d @ T_bc[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    cosi = np.abs((normals * d).sum(-1))
    out = depth.copy()
    out[(depth > 0) & (cosi < cos_max) & (rng.random(depth.shape) < p)] = 0
    return out


@pytest.mark.parametrize("seed,dist,height", [(31, 2.8, 1.5), (33, 2.7, 1.5), (22, 2.6, 1.45)])
def test_top_layer_fronts_found_when_the_far_top_drops_out(synth, seed, dist, height):
    rng = np.random.default_rng(seed)
    stack = synth.make_stack(rng, SIZE, layers=3, interlock=False, gap=0.0)
    meshes = stack_meshes(synth, stack)
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    # seen from the pallet's short side (-x): width faces (0.3 m), 1.2 m of top behind each
    xs = [T[0, 3] for T, _, _ in stack]
    front_x = min(xs) - SIZE[0] / 2
    eye = np.array([front_x - dist, 0.05, height])
    pitch = math.radians(14.5)
    target = eye + np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    T_bc = synth.look_at(eye, target)
    depth, gid, _, normals = synth.render(meshes, T_bc, intr)
    depth = _grazing_dropouts(depth, normals, T_bc, intr, rng)
    depth = synth.tof_noise(depth, rng)
    top = max(T[2, 3] for T, _, _ in stack)
    # the top layer's front row: its faces are seen whole, and the top behind them too
    front_row = [T for T, _, _ in stack if T[2, 3] > top - 0.01 and T[0, 3] < min(xs) + 0.01]
    assert len(front_row) == 2
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    cents = [d.T[:3, 3] for d in dets]
    for T in front_row:
        err = min((np.linalg.norm(c - T[:3, 3]) for c in cents), default=np.inf)
        assert err < 0.02, f"top-layer front box at {np.round(T[:3, 3], 3)} not found ({err:.3f} m)"
    # and nothing false: every detection is one of the cartons (within 2 cm), none twice
    boxes = [T for T, _, _ in stack]
    hit = []
    for c in cents:
        dist_ = [np.linalg.norm(c - T[:3, 3]) for T in boxes]
        k = int(np.argmin(dist_))
        assert dist_[k] < 0.02, f"false box at {np.round(c, 3)}"
        hit.append(k)
    assert len(hit) == len(set(hit))
