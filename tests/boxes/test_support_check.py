"""Support/height plausibility of detected boxes (cellctl.vision.boxsupport) on ray-cast scenes:
a solid pallet top, taller cartons and true stacks, through the API and `cellctl detect-boxes`."""
import json

import cv2
import numpy as np
import pytest

from cellctl.frame import Intrinsics
from cellctl.vision.boxes import detect_boxes
from cellctl.vision.boxsupport import verify_support
from conftest import cli

SIZE = (0.40, 0.30, 0.25)
INTR = Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)


def render_scene(synth, parts, *, eye=(0.12, -0.08, 2.1), target=(0.0, 0.0, 0.0), seed=0, pallet=None):
    """Floor + optional EUR pallet + boxes [(size, centre xyz, yaw deg)], ToF noise -> (depth, T_base_camera)."""
    floor = np.eye(4)
    floor[2, 3] = -0.01
    meshes = [synth._box_mesh((8.0, 8.0, 0.02), floor)]
    if pallet == "eur":
        meshes += synth._pallet_meshes(np.eye(4))
    for size, c, yaw in parts:
        T = np.eye(4)
        a = np.radians(yaw)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:3, 3] = c
        meshes.append(synth._box_mesh(size, T))
    T_bc = synth.look_at(eye, target, up=(0.3, 1.0, 0.0))
    depth, *_ = synth.render(meshes, T_bc, INTR)
    return synth.tof_noise(depth, np.random.default_rng(seed)), T_bc


def write_scene(d, depth, T_bc):
    cv2.imwrite(str(d / "depth.png"), np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16))
    (d / "intr.json").write_text(json.dumps(INTR.to_json()))
    (d / "extr.json").write_text(json.dumps({"T_base_camera": T_bc.tolist()}))
    return ["--depth", d / "depth.png", "--intrinsics", d / "intr.json"], ["--cam-to-base", d / "extr.json"]


def cli_boxes(tmp_path, depth, T_bc, size=SIZE, base=True):
    src, extr = write_scene(tmp_path, depth, T_bc)
    rc, out, err = cli(*src, "--box-size", *size, *(extr if base else []), "--json")
    assert rc == 0, err
    return json.loads(out)["boxes"]


def both_frames(depth, T_bc, size=SIZE):
    """(raw detections, support check) in the base frame and in the camera frame."""
    out = []
    for T in (T_bc, None):
        dets = detect_boxes(depth, INTR, size, T_base_camera=T)
        out.append((dets, verify_support(dets, depth, INTR, T_base_camera=T, box_size=size)))
    return out


@pytest.mark.parametrize("slab", [(1.2, 0.8, 0.144), (1.2, 1.0, 0.144)])
def test_solid_pallet_top_is_not_tiled_as_boxes(synth, tmp_path, slab):
    depth, T_bc = render_scene(synth, [(slab, (0.0, 0.0, slab[2] / 2), 4.0)])
    # a 0.25 m box on the slab top would reach 0.106 m through the floor seen beside it
    assert cli_boxes(tmp_path, depth, T_bc) == []
    assert cli_boxes(tmp_path, depth, T_bc, base=False) == []
    for dets, chk in both_frames(depth, T_bc):
        assert chk.kept == [] and len(chk.rejected) == len(dets)
        assert all("floor" in why or "layer" in why for _, why in chk.rejected)


def test_taller_carton_on_a_pallet_is_not_the_requested_box(synth, tmp_path):
    # one 0.40 x 0.30 x 0.35 carton in the middle of an EUR pallet, 0.40 x 0.30 x 0.25 requested
    depth, T_bc = render_scene(synth, [((0.4, 0.3, 0.35), (0.02, -0.03, 0.144 + 0.175), 10.0)], pallet="eur")
    assert cli_boxes(tmp_path, depth, T_bc) == []
    assert cli_boxes(tmp_path, depth, T_bc, base=False) == []
    for _, chk in both_frames(depth, T_bc):
        assert chk.kept == [] and all("float" in why for _, why in chk.rejected)
    # the same carton asked for with its own height is reported, once, with that size
    boxes = cli_boxes(tmp_path, depth, T_bc, size=(0.4, 0.3, 0.35))
    assert len(boxes) == 1
    assert abs(boxes[0]["T"][2][3] - (0.144 + 0.175)) < 0.01


def test_taller_carton_on_the_floor(synth, tmp_path):
    # a 0.6 x 0.4 x 0.3 carton on the floor: its top is two 0.4 x 0.3 faces, but 5 cm too high
    depth, T_bc = render_scene(synth, [((0.6, 0.4, 0.3), (0.05, 0.0, 0.15), -7.0)], seed=3)
    assert cli_boxes(tmp_path, depth, T_bc) == []
    for _, chk in both_frames(depth, T_bc):
        assert chk.kept == []


@pytest.mark.parametrize("case", ["interlocked", "flush", "floor", "on_slab"])
def test_true_boxes_are_kept(synth, case):
    rng = np.random.default_rng(5)
    pallet = None
    size = SIZE
    if case == "interlocked":
        size, pallet = SIZE, "eur"
        parts = [(sz, tuple(T[:3, 3]), np.degrees(np.arctan2(T[1, 0], T[0, 0])))
                 for T, sz, _ in synth.make_stack(rng, SIZE, layers=2, interlock=True, partial=0.4)]
    elif case == "flush":
        # 2 x 2 cartons of 0.6 x 0.4 cover the EUR pallet exactly: the deck is never seen
        size, pallet = (0.6, 0.4, 0.3), "eur"
        parts = [(sz, tuple(T[:3, 3]), np.degrees(np.arctan2(T[1, 0], T[0, 0])))
                 for T, sz, _ in synth.make_stack(rng, size, layers=1, interlock=False, gap=0.0)]
    elif case == "floor":
        parts = [(SIZE, (0.1, 0.05, 0.125), 20.0), (SIZE, (-0.35, -0.2, 0.125), -5.0)]
    else:
        parts = [((1.2, 0.8, 0.144), (0.0, 0.0, 0.072), 0.0), (SIZE, (0.2, 0.1, 0.144 + 0.125), 0.0)]
    depth, T_bc = render_scene(synth, parts, eye=(0.2, -0.1, 2.6), pallet=pallet, seed=7)
    truth = np.array([c for sz, c, _ in parts if tuple(sz) == tuple(size)])
    for (dets, chk), T in zip(both_frames(depth, T_bc, size), (np.eye(4), np.linalg.inv(T_bc))):
        true_dets = [d for d in dets if np.min(np.linalg.norm(truth @ T[:3, :3].T + T[:3, 3] - d.T[:3, 3], axis=1)) < 0.05]
        assert true_dets, "the scene must show boxes"
        kept = {id(d) for d in chk.kept}
        assert all(id(d) in kept for d in true_dets), [why for _, why in chk.rejected]
        if case == "on_slab":
            # the slab's top around the box is no box of this height (the floor is 0.144 m below it)
            assert len(chk.kept) == len(true_dets) == 1
        else:
            assert chk.rejected == []


def test_box_size_units(synth, tmp_path):
    depth, T_bc = render_scene(synth, [(SIZE, (0.0, 0.0, 0.125), 0.0)])
    src, extr = write_scene(tmp_path, depth, T_bc)
    rc, out, err = cli(*src, "--box-size", 400, 300, 250, "--json")
    assert rc == 2 and out == "" and "metres" in err and "0.4 0.3 0.25" in err
    rc, out, err = cli(*src, "--box-size", 2.0, 0.3, 0.25, *extr, "--json")
    assert rc == 0 and "warning" in err and "metres" in err
    assert set(json.loads(out)) == {"boxes", "time_ms"}


def test_bad_arguments():
    with pytest.raises(ValueError, match="depth with intrinsics, or points"):
        verify_support([object()])
    with pytest.raises(ValueError, match="unknown"):
        verify_support([], points=np.zeros((10, 3)), band_width=3)
    assert verify_support([], points=np.zeros((10, 3))).kept == []


def test_depalletize_perception_refuses_a_solid_pallet_top(synth):
    """The depalletize task's perception (detector + support check) sees no box on an empty solid
    pallet, and names the refused ones, while a real box on it is kept."""
    from cellctl.tasks.depalletize import _detect, _plausible

    from cellctl.frame import Frame

    slab = ((1.2, 0.8, 0.144), (0.0, 0.0, 0.072), 0.0)
    for parts, want in (([slab], 0), ([slab, (SIZE, (0.2, 0.1, 0.144 + 0.125), 0.0)], 1)):
        depth, T_bc = render_scene(synth, parts, eye=(0.2, -0.1, 2.6), seed=7)
        frame = Frame(points=np.zeros((0, 3), np.float32), stamp=0.0, camera_id="sim", intrinsics=INTR,
                      depth=depth)
        boxes, refused = _plausible(_detect(frame, T_bc, list(SIZE), None), frame, T_bc, SIZE)
        assert len(boxes) == want
        assert all(set(r) == {"T", "reason"} and ("floor" in r["reason"] or "layer" in r["reason"]) for r in refused)
        if want:
            assert abs(boxes[0].T[2, 3] - (0.144 + 0.125)) < 0.01


@pytest.mark.parametrize("eye", [(0.1, -2.0, 1.1), (-0.2, -1.8, 0.9)])
def test_box_on_a_narrow_post_seen_from_the_front(synth, eye):
    """A carton resting on a post narrower than itself (0.43 m, no whole number of box heights):
    beside it the floor is far below, but its front face is seen from its lower to its upper
    edge, so its height is measured and it is kept. A taller carton on a post (0.23 m: no whole
    number of box heights under the requested box's top either), whose lower edge the requested
    face does not reach, is still refused."""
    post = ((0.10, 0.10, 0.43), (0.0, 0.0, 0.215), 0)
    depth, T_bc = render_scene(synth, [post, (SIZE, (0.0, 0.0, 0.43 + SIZE[2] / 2), 5)], eye=eye, target=(0, 0, 0.5))
    dets = detect_boxes(depth, INTR, SIZE, T_base_camera=T_bc)
    chk = verify_support(dets, depth, INTR, T_base_camera=T_bc, box_size=SIZE)
    assert len(chk.kept) == 1 and not chk.rejected
    assert np.linalg.norm(chk.kept[0].T[:3, 3] - [0.0, 0.0, 0.43 + SIZE[2] / 2]) < 0.01
    tall = (SIZE[0], SIZE[1], 0.32)
    post = ((0.10, 0.10, 0.23), (0.0, 0.0, 0.115), 0)
    depth, T_bc = render_scene(synth, [post, (tall, (0.0, 0.0, 0.23 + tall[2] / 2), 5)], eye=eye, target=(0, 0, 0.5))
    dets = detect_boxes(depth, INTR, SIZE, T_base_camera=T_bc)
    assert verify_support(dets, depth, INTR, T_base_camera=T_bc, box_size=SIZE).kept == []
