"""A layer with a few cartons of another size: only those are refused, not the whole layer."""
import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes

SIZE = (0.30, 0.20, 0.20)
WRONG = (0.26, 0.20, 0.20)


def make_layer(synth):
    """One 4 x 4 layer of 0.30 x 0.20 cartons on a EUR pallet, two slots holding a 0.26 m carton,
    camera 2.4 m overhead, ToF noise (VGA)."""
    rng = np.random.default_rng(33)
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.01],
                                                           [0, 0, 0, 1.0]]))]
    meshes += synth._pallet_meshes(np.eye(4))
    boxes = []
    for k, (x, y) in enumerate(synth._layer_grid(SIZE[0], SIZE[1], 0.004, rng)):
        sz = WRONG if k in (2, 5) else SIZE
        T = np.eye(4)
        T[:3, 3] = [x + rng.uniform(-0.002, 0.002), y + rng.uniform(-0.002, 0.002),
                    synth.PALLET[2] + sz[2] / 2]
        boxes.append((T, sz))
        meshes.append(synth._box_mesh(sz, T))
    intr = Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)
    T_bc = synth.look_at((0.05, -0.03, synth.PALLET[2] + 0.2 + 2.4), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    depth, *_ = synth.render(meshes, T_bc, intr)
    return synth.tof_noise(depth, rng), intr, T_bc, boxes


@pytest.fixture(scope="module")
def layer(synth):
    return make_layer(synth)


def test_two_smaller_cartons_refuse_only_themselves(layer):
    """Audit B6: two 0.26 m cartons in a layer of 0.30 m ones made the whole layer disappear."""
    depth, intr, T_bc, boxes = layer
    dets = detect_boxes(depth, intr, SIZE, T_base_camera=T_bc)
    right = [T for T, sz in boxes if sz == SIZE]
    wrong = [T for T, sz in boxes if sz != SIZE]
    for T in wrong:
        assert all(np.linalg.norm(d.T[:2, 3] - T[:2, 3]) > 0.06 for d in dets)
    err = [min((np.linalg.norm(d.T[:3, 3] - T[:3, 3]) for d in dets), default=np.inf) for T in right]
    assert len(dets) == len(right)
    assert max(err) < 0.01, err
