"""Recognition of a flat CAD part in the views where it is easy to get wrong: standing on its edge
on the floor (its resting face touches the floor, which must not count as the part's surface nor
as clutter continuing it), and seen from its plain face with the boss behind it showing past an
edge (the half turn about the face normal hides the boss and fits the plain face just as well)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from cellctl.vision import recognize as rec
from cellctl.vision.recognize_synth import cad_part, random_bin, render

K = np.array([[572.4, 0, 320], [0, 572.4, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def part():
    return rec.prepare_model(mesh=cad_part()).warm()


def _scene(R: np.ndarray, xy, lift: float):
    """The CAD part at rotation ``R`` (world, z up) above ``xy``, its lowest point ``lift`` metres
    over the floor, ray cast from 0.5 m above; returns (points, viewpoint, T_camera_model)."""
    mesh = cad_part()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (xy[0], xy[1], 0.0)
    m = o3d.geometry.TriangleMesh(mesh)
    m.transform(T)
    dz = lift - np.asarray(m.vertices)[:, 2].min()
    m.translate((0.0, 0.0, dz))
    T[2, 3] += dz
    pts, gidx, _, T_wc = render([m], 0.4, K=K, shape=(480, 640), height=0.5, noise=0.0008,
                                rng=np.random.default_rng(0))
    return pts, rec.estimate_viewpoint(pts, gidx, (480, 640)), np.linalg.inv(T_wc) @ T


def _errors(model, T, T_true):
    """(centre error / diameter, rotation error in degrees)."""
    c = np.linalg.norm(T[:3, :3] @ model.centre + T[:3, 3] - T_true[:3, :3] @ model.centre - T_true[:3, 3])
    cos = (np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2
    return c / model.diameter, float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_plate_standing_on_edge_found(part):
    """The plate on its long edge, its faces almost parallel to the view: found, one instance
    (the revision before reported nothing: the floor beside the plate's far face counted as
    surface the plate explains, and the floor continuing from there as clutter)."""
    R = (Rotation.from_euler("z", 0.3) * Rotation.from_euler("x", -np.pi / 2)).as_matrix()
    pts, vp, T_true = _scene(R, (0.06, 0.04), 0.0)
    found = rec.recognize(part, pts, viewpoint=vp)
    assert len(found) == 1, f"{len(found)} instances, scores {[round(i.score, 3) for i in found]}"
    dc, dr = _errors(part, found[0].T_scene_model, T_true)
    assert dc < 0.01 and dr < 2.0, f"centre error {dc:.3f} d, rotation error {dr:.1f} deg"


@pytest.mark.parametrize("tilt_deg", [28, 35])
def test_plain_face_view_not_half_turned(part, tilt_deg):
    """Plain face to the camera, boss pointing away, tilted so that the boss shows past the
    plate's edge: the true pose, not its half turn about the face normal (which hides the boss
    and fits the plain face as well; it scored 0.03 higher, the boss's grazing side being only
    partly seen, and was reported before)."""
    R = (Rotation.from_rotvec(np.radians(tilt_deg) * np.array([-1.0, 0.0, 0.0]))
         * Rotation.from_euler("x", np.pi)).as_matrix()
    pts, vp, T_true = _scene(R, (0.03, 0.02), 0.02)
    found = rec.recognize(part, pts, viewpoint=vp)
    assert len(found) == 1, f"{len(found)} instances"
    dc, dr = _errors(part, found[0].T_scene_model, T_true)
    assert dc < 0.01 and dr < 2.0, f"centre error {dc:.3f} d, rotation error {dr:.1f} deg"


def _bin_pose_near(seed: int, n: int, g: int, model):
    """Recognize the bench-style bin ``seed`` (``n`` CAD parts, 640 x 480, 0.8 mm noise); returns
    the rotation error (deg) of the instance nearest part ``g`` (within 0.1 diameters), or None."""
    sc = random_bin(cad_part(), n, seed=seed, spread=0.65, noise=0.0008, shape=(480, 640), fx=572.4)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    found = rec.recognize(model, sc.points, params=rec.RecognitionParams(max_instances=15), viewpoint=vp)
    best = None
    for inst in found:
        dc, dr = _errors(model, inst.T_scene_model, sc.poses[g])
        if dc < 0.1 and (best is None or dc < best[0]):
            best = (dc, dr)
    return None if best is None else best[1]


@pytest.mark.parametrize("seed,n,g", [(3006, 7, 1), (5000, 4, 3)])
def test_boss_hidden_by_neighbour_not_half_turned(part, seed, n, g):
    """Plates whose boss faces the camera but is partly hidden behind a neighbour: the hidden
    boss points cost the true pose fitness that its half turn about the face normal (boss tucked
    behind the plate) does not lose, while only the true pose accounts for the 31 / 47 scene
    points of the boss seen past the neighbour. The true pose is reported (the turn was before:
    on seed 3006 the tie-break weighed the hidden points; on seed 5000 the hypothesis ICP slid
    the true rival off, and the rivals were decided before the neighbours were found)."""
    err = _bin_pose_near(seed, n, g, part)
    assert err is not None and err < 2.0, f"part {g}: rotation error {err}"


def test_two_sided_evidence_keeps_the_better_fit(part):
    """A plate whose turn about the face normal accounts for 39 scene points off the true pose's
    surface while the true pose accounts for 27 off the turn's: with the hidden points left out
    both fit alike, and the net 12 points are no reason to leave the better-scored true pose
    (taken as such, the turn was reported)."""
    err = _bin_pose_near(5007, 9, 2, part)
    assert err is not None and err < 2.0, f"rotation error {err}"
