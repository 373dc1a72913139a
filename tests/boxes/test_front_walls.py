"""Front (mobile-manipulator) views of pallet stacks: which face a wall shows, wrong-size cartons on top."""
import math

import numpy as np
import pytest

from cellctl.vision.boxes import detect_boxes

# Scenes pinned with overlapping=True are built as the generator built them before it kept
# cartons apart (bench/synth_pallet.py ``separate``): their cartons interpenetrate by 1-9 mm of
# jitter (201, 551, 821) or by the 1.25 L cartons (427, 1027). The tests check a mechanism on
# that exact depth image; the separated scenes of the same seeds differ (docs/boxes.md, round 11).


def _match(dets, scene):
    """Required boxes found (centre within half the smallest face side), detections on no
    requested box, and the yaw error (deg, modulo 180) of each match."""
    L, W, H = scene.box_size
    thr = 0.5 * min(W, H)
    required = [g for g in scene.boxes if g.requested and g.visible >= 0.6]
    found, yaw, false = 0, [], 0
    for d in dets:
        near = [g for g in scene.boxes if np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < thr]
        if not near or not any(g.requested for g in near):
            false += 1
            continue
        g = min(near, key=lambda g: np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]))
        if not g.requested:
            false += 1
            continue
        a = math.degrees(math.atan2(d.T[1, 0], d.T[0, 0]) - math.atan2(g.T[1, 0], g.T[0, 0]))
        yaw.append(abs((a + 90) % 180 - 90))
    for g in required:
        if any(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < thr for d in dets):
            found += 1
    return len(required), found, false, yaw


def _detect(sc):
    """Detections on a synthetic front scene (the benchmark's call) and their _match figures."""
    dets = detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    return dets, _match(dets, sc)


@pytest.fixture(scope="module")
def wrong_top(synth):
    # a front view of a stack whose top layer holds cartons of other sizes (same face height)
    return synth.make_scene(np.random.default_rng(200), kind="wrong", view="front")


def test_boxes_below_wrong_size_cartons_are_found_and_the_wrong_ones_refused(wrong_top):
    sc = wrong_top
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    # the row below a wrong-size face is not refused with it; the wrong-size cartons (their top,
    # seen behind the face, is no whole number of box depths) are not reported
    assert found == req
    assert false == 0
    assert max(yaw) < 2.0


@pytest.fixture(scope="module")
def interlocked_wall(synth):
    # a front view of an interlocked stack: the upper row shows width faces, 4 x 0.4 m = 3 x 0.6 m
    return synth.make_scene(np.random.default_rng(201), kind="stray", view="front", overlapping=True)


def test_wall_row_orientation_from_the_depth_profile(interlocked_wall):
    sc = interlocked_wall
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 6
    assert found == req and false == 0
    # every face in its true orientation (a row of the other face kind gives 90 deg errors)
    assert max(yaw) < 2.0
    for d in dets:
        g = min(sc.boxes, key=lambda g: np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]))
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.01


@pytest.fixture(scope="module")
def flipped_row(synth):
    # a front view of a partial top layer whose first tiling laid the row out with the wrong
    # face kind: the top seen behind a face refuses it and the row is tiled again
    return synth.make_scene(np.random.default_rng(426), kind="partial", view="front")


def test_a_row_tiled_again_with_the_other_face_keeps_no_face_of_the_first_tiling(flipped_row):
    sc = flipped_row
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    # the first tiling's face in the row of the refused one (a bottom box read through its
    # width face, 15 cm off) is dropped with the row; the re-tiling's faces are the true ones
    assert false == 0
    assert found >= req - 1          # measured: the 97 % seen right-hand bottom box is missed
    assert max(yaw) < 2.0


@pytest.fixture(scope="module")
def wrong_depth_top(synth):
    # a front view (camera above the stack) of a top layer of cartons with the requested front
    # face but 0.8 of its depth
    return synth.make_scene(np.random.default_rng(212), kind="wrong", view="front")


def test_cartons_of_another_depth_are_refused_by_the_top_seen_behind_them(wrong_depth_top):
    sc = wrong_depth_top
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    # their top, seen behind the upper edge, ends at the carton's own depth: the flying pixels
    # past its far edge (on the rays, sinking below the top) do not lengthen it
    assert false == 0
    assert found == req
    assert max(yaw) < 2.0


@pytest.fixture(scope="module")
def wider_on_top(synth):
    # a front view from above the stack: a wrong-size carton of the top layer whose face is wider
    # than the requested one, one side measured, the other hidden by a carton standing in front
    return synth.make_scene(np.random.default_rng(427), kind="wrong", view="front", overlapping=True)


def test_a_wider_face_with_a_hidden_side_is_refused_by_its_upper_rim(wider_on_top):
    sc = wider_on_top
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    # the rim seen from above runs from the measured side to the neighbour's top in front,
    # wider than the requested face: no box of the requested size is reported there
    assert false == 0
    assert found == req


@pytest.fixture(scope="module")
def wider_row_end(synth):
    # a front view of a stack whose top layer holds cartons 1.25 x as wide as requested, their
    # free sides beyond the edge search of a requested face
    return synth.make_scene(np.random.default_rng(415), kind="wrong", view="front")


def test_a_face_whose_plane_runs_on_past_an_unmeasured_side_is_refused(wider_row_end):
    sc = wider_row_end
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    # the wall runs on 8 cm past the face's unmeasured side, then drops: a wider carton, no
    # requested face; the requested cartons below are all found
    assert false == 0
    assert found == req


def test_a_partial_top_row_at_several_depths_is_tiled_with_both_faces(synth):
    # generator front scene 808 (partial interlocked layer on top: width faces set back from each
    # other, one 0.35 m further back): the top seen behind the whole row fits the length faces'
    # depth, which left no face to place; both faces are then tried, each checked by its own top
    sc = synth.make_scene(np.random.default_rng(808), kind="partial", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    upper = [g for g in sc.boxes if g.requested and g.visible >= 0.6 and g.T[2, 3] > 0.3]
    assert len(upper) == 3
    upper_found = sum(any(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.09 for d in dets) for g in upper)
    assert upper_found >= 2          # was 0
    assert false == 0
    assert max(yaw) < 2.0


def test_a_wall_top_run_carried_on_by_one_image_column_decides_no_orientation(synth):
    # generator front scene 821 (interlocked 0.4 x 0.3 cartons, the middle row of width faces
    # standing out under a set-back row of length faces): four returns in one image column
    # carried the top seen behind the middle row from about 0.15 m to 0.28 m, the length faces'
    # depth, and that row was tiled 3 x 0.4 m instead of 4 x 0.3 m
    sc = synth.make_scene(np.random.default_rng(821), kind="interlock", view="front", overlapping=True)
    dets, (req, found, false, yaw) = _detect(sc)
    assert req == 10
    assert found == req
    assert false == 0
    # the middle row (width faces): each box found with its own yaw
    middle = [g for g in sc.boxes if g.visible >= 0.6 and 0.4 < g.T[2, 3] < 0.6]
    assert len(middle) == 4
    for g in middle:
        d = min(dets, key=lambda d: np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]))
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.02
        assert abs(d.T[:3, 0] @ g.T[:3, 0]) > math.cos(math.radians(2.0))


def test_two_detections_sharing_space_are_not_both_reported(synth):
    # generator front scene 849 (interlocked 0.35 x 0.25 cartons): the bottom row was also tiled
    # from the plane of the row above; a face 9.4 cm beside a detected one (more than the centre
    # distance that merged duplicates) gave a box overlapping it by half its volume
    sc = synth.make_scene(np.random.default_rng(849), kind="interlock", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert found == req == 7
    assert false == 0
    half = 0.5 * np.asarray(sc.box_size)
    for i, a in enumerate(dets):
        for b in dets[i + 1:]:
            # no corner of one box lies deep (2 cm) inside another
            ca = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
            X = ca @ a.T[:3, :3].T + a.T[:3, 3]
            inside = np.all(np.abs((X - b.T[:3, 3]) @ b.T[:3, :3]) < half - 0.02, axis=1)
            assert not inside.any()


def test_a_face_placed_off_its_carton_slides_onto_the_strip_it_left(synth):
    # generator front scene 210 (column stack of 0.6 x 0.4 x 0.3 cartons): the greedy tiling put
    # the middle-left face 4.5 cm off its carton, and the plane strip it left at the stack's side
    # refused it; the face now slides onto that strip and is found where its carton is
    sc = synth.make_scene(np.random.default_rng(210), kind="stack", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert found == req == 6
    assert false == 0
    for g in sc.boxes:
        if g.requested and g.visible >= 0.6:
            assert min(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) for d in dets) < 0.01


# Generator front scenes that a greedy tiling got wrong: every required box found with its own
# yaw and no false positive. Each entry: (what it checks, generator seed, kind, required boxes).
WHOLE_WALL_CASES = [
    # generator front scene 861 (a column stack of 0.35 x 0.25 x 0.18 cartons, three rows of
    # three length faces): the greedy tiling laid the top row as width + width + length + width
    # faces, which its measured extent refused; tiled again with length faces only it is found
    pytest.param(861, "stack", 9, id="a_row_refused_for_mixed_faces_is_tiled_again_with_one_face"),
    # generator front scene 823 (interlocked 0.4 x 0.3 cartons): the bottom row of three length
    # faces (1.2 m = 4 x 0.3 m) was tiled width + length + width + width and refused for its
    # extent; both single-face tilings cover it, and the depth profile (one plane per carton)
    # picks the length faces
    pytest.param(823, "stray", 7, id="a_mixed_row_that_both_faces_tile_is_decided_by_its_depth_profile"),
    # generator front scene 815 (partial interlocked top layer of width faces): the top seen
    # behind the whole top row fitted the length faces' depth; the one length face placed there
    # was refused by the top behind itself, so both faces are tried and the width faces found
    pytest.param(815, "partial", 7, id="a_wall_orientation_that_every_face_contradicts_is_given_up"),
    # generator front scene 220 (partial interlocked layer): the middle row of four width faces
    # was tiled with the length faces the top behind the wall fitted, and its measured extent
    # refused them all; both faces are then tried and the width faces found
    pytest.param(220, "partial", 10, id="a_wall_orientation_whose_row_is_refused_for_its_extent_is_given_up"),
    # generator front scene 551 (interlocked 0.4 x 0.3 cartons, camera 6 cm above the stack top):
    # the middle row of four width faces (1.2 m = 3 x 0.4 m) is not decided by its depth profile,
    # but two of the three seams between its cartons show as columns of pixels seeing deep into
    # the gaps; the length tiling's cuts show none
    pytest.param(551, "interlock", 10, id="a_row_orientation_from_the_thin_seams_seen_in_the_raw_depth"),
    # generator front scene 521 (column stack of 0.4 x 0.3 x 0.25 cartons): the greedy tiling put
    # a width face (0.30 m) where a length face stands and left 12 cm of plane beside it; face and
    # strip together are the length face, which takes its place
    pytest.param(521, "stack", 9, id="a_width_face_and_the_strip_beside_it_become_the_length_face"),
    # generator front scene 814 (interlocked 0.4 x 0.3 cartons, camera level with the top): the
    # top row of four width faces was tiled with three length faces; its depth profile fits the
    # width cuts better but not by half, and only the near seam (the camera is off to that side)
    # shows pixels seeing deep into the gap: profile gain and that seam together flip the row
    pytest.param(814, "interlock", 7, id="a_row_orientation_from_one_thin_seam_and_the_profile_gain"),
    # generator front scene 1346 (interlocked 0.6 x 0.4 cartons): a row of three width faces
    # tiled with two length faces whose first face sits one raster cell lower than the second:
    # the row must be tested whole (a chain from its leftmost face), not as two pieces
    pytest.param(1346, "interlock", 7, id="a_row_whose_faces_sit_a_cell_apart_in_height_is_tested_whole"),
]


@pytest.mark.parametrize("seed,kind,required", WHOLE_WALL_CASES)
def test_a_wall_the_greedy_tiling_got_wrong_is_found_whole(synth, seed, kind, required):
    sc = synth.make_scene(np.random.default_rng(seed), kind=kind, view="front", overlapping=seed == 551)
    dets, (req, found, false, yaw) = _detect(sc)
    assert req == required
    assert found == req
    assert false == 0
    assert max(yaw) < 2.0


def test_narrower_carton_beside_a_coplanar_neighbour_is_not_reported(synth):
    # a front view whose top layer holds only wrong-size cartons; a 0.24 m wide one stands 7 mm
    # from a coplanar 0.375 m one: a 0.30 m face laid over both passed every side check (one side
    # unmeasured); its upper rim, seen from above, is 0.234 m wide between a drop and the
    # neighbour's top in front, so the face is refused
    sc = synth.make_scene(np.random.default_rng(1027), kind="wrong", view="front", overlapping=True)
    dets, (req, found, false, yaw) = _detect(sc)
    assert false == 0


def test_a_dropout_across_a_rim_does_not_narrow_it(synth):
    # a plain front stack of 0.3 m cartons, camera above the top: the rim of the upper left face
    # has a 2.4 cm dropout beside its middle; the rim resumes past it over the intact face, so
    # it bounds nothing and the face is kept
    sc = synth.make_scene(np.random.default_rng(238), kind="stack", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 6
    assert found == req and false == 0


def test_flying_pixels_past_the_top_do_not_decide_the_wall_face(synth):
    # an interlocked front view whose upper row shows four width faces: the top behind it, two
    # 0.35 m boxes deep (0.70 m), reads 0.78 m to the last return (flying pixels past its far
    # edge), a whole number of 0.25 m depths, which made the row length faces only; without the
    # flying pixels it fits neither clearly and both faces are tried
    # (the lower row's left box came out turned 90 deg, 7 cm off, until round 14: see the next test)
    sc = synth.make_scene(np.random.default_rng(1061), kind="stray", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 7
    assert found == req and false == 0
    upper = [g for g in sc.boxes if g.requested and g.visible >= 0.6 and g.T[2, 3] > 0.33]
    assert len(upper) == 4
    for g in upper:
        d = min(dets, key=lambda d: np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]))
        assert np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]) < 0.01
        assert abs(float(d.T[:3, 0] @ g.T[:3, 0])) > 0.999      # width face: x along the depth


def test_a_lower_face_tiled_on_the_plane_of_the_row_above_gives_way(synth):
    # the same scene: the wall's two rows stand 2 cm apart in depth, each its own layer plane.
    # The lower row's left carton was also tiled on the upper row's plane, as a width face (its
    # surface 2 cm off that plane, whose other faces lie on it), and that face outscored the
    # length face tiled on the lower row's own plane: the box was reported turned 90 deg. Now the
    # face on its own plane is kept: every box found with its yaw, none turned
    sc = synth.make_scene(np.random.default_rng(1061), kind="stray", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 7
    assert found == req and false == 0
    assert len(yaw) == len(dets)
    assert max(yaw) < 10.0


def test_a_row_of_wider_cartons_whose_extent_fits_requested_faces_is_refused(synth):
    # generator front scene 1335 (0.3 x 0.3 x 0.2 requested; the top layer holds four 0.375 m
    # wide cartons, 4 x 0.375 m = 5 x 0.30 m): the five requested faces tiled over the row passed
    # every face test, each side a seam; its depth profile fits four cartons (one plane each)
    # far better than five, so the row is no requested one. The requested cartons below are found
    sc = synth.make_scene(np.random.default_rng(1335), kind="wrong", view="front")
    dets, (req, found, false, yaw) = _detect(sc)
    assert req >= 3
    assert false == 0
    assert found == req
