"""Multi-instance recognition in synthetic bins (ray-cast piles of a CAD-like part with occlusion
and depth noise): every well-visible instance found, no false instance, poses accurate."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import pose_error
from scipy.spatial import cKDTree

from cellctl.vision import recognize as rec
from cellctl.vision.recognize_synth import cad_part, random_bin


@pytest.fixture(scope="module")
def part():
    mesh = cad_part()
    return mesh, rec.prepare_model(mesh=mesh)


@pytest.mark.parametrize("seed,n,spread,noise", [
    (4, 5, 0.7, 0.0005),
    # a dense pile: parts lying against each other, whose surfaces continue one another (the
    # verification must not count a neighbour's surface as clutter)
    (9, 9, 0.65, 0.0008),
])
def test_bin_instances(part, seed, n, spread, noise):
    mesh, model = part
    sc = random_bin(mesh, n, seed=seed, spread=spread, shape=(240, 320), fx=286.0, noise=noise)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    found = rec.recognize(model, sc.points, viewpoint=vp)
    matched = set()
    for inst in found:
        errs = [pose_error(inst.T_scene_model, T, model.centre) for T in sc.poses]
        k = int(np.argmin([e[1] for e in errs]))
        rot, dist = errs[k]
        # ADD-S (BOP): a part seen from its featureless side may come out flipped; the surfaces
        # must still coincide
        est = model.dense @ inst.T_scene_model[:3, :3].T + inst.T_scene_model[:3, 3]
        gt = model.dense @ sc.poses[k][:3, :3].T + sc.poses[k][:3, 3]
        add_s = float(cKDTree(gt).query(est)[0].mean())
        assert dist < 0.05 * model.diameter and add_s < 0.05 * model.diameter, \
            f"false or inaccurate instance: {rot:.2f} deg {dist * 1000:.1f} mm ADD-S {add_s * 1000:.1f} mm"
        assert k not in matched, "one instance reported twice"
        matched.add(k)
    want = {k for k, v in enumerate(sc.visible) if v >= 0.5}
    assert want <= matched, f"missed instances {sorted(want - matched)} (visible {sc.visible.round(2)})"


def test_model_validation():
    with pytest.raises(ValueError):
        rec.prepare_model(np.zeros((5, 3)))
    with pytest.raises(ValueError):
        rec.recognize(rec.prepare_model(np.random.default_rng(0).random((200, 3))), np.zeros((3, 3)))


def test_identical_inputs_identical_instances(part):
    """Open3D's multi-threaded plane fit and ICP reductions vary from run to run; recognize must
    not (it runs Open3D on one thread and restores the caller's setting)."""
    import open3d as o3d

    mesh, model = part
    sc = random_bin(mesh, 4, seed=21, spread=0.7, shape=(240, 320), fx=286.0, noise=0.0005)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    prev = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(2)
    try:
        runs = [rec.recognize(model, sc.points, viewpoint=vp) for _ in range(3)]
        assert o3d.utility.get_max_threads() == 2
    finally:
        o3d.utility.set_max_threads(prev)
    assert runs[0], "nothing found"
    for other in runs[1:]:
        assert len(other) == len(runs[0])
        for a, b in zip(runs[0], other):
            assert np.array_equal(a.T_scene_model, b.T_scene_model) and a.score == b.score


def test_same_instances_for_any_number_of_workers(part):
    """The worker threads (voting, hypothesis ICP, rivals, scene preparation) change the time,
    never the instances: 1 and 2 workers give identical poses and scores."""
    mesh, model = part
    sc = random_bin(mesh, 5, seed=4, spread=0.7, shape=(240, 320), fx=286.0, noise=0.0005)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    one = rec.recognize(model, sc.points, viewpoint=vp, params=rec.RecognitionParams(workers=1))
    two = rec.recognize(model, sc.points, viewpoint=vp, params=rec.RecognitionParams(workers=2))
    assert one, "nothing found"
    assert len(one) == len(two)
    for a, b in zip(one, two):
        assert np.array_equal(a.T_scene_model, b.T_scene_model) and a.score == b.score



def test_pose_memo_changes_no_instance(part, monkeypatch):
    """A pose's final ICP and verification run once per ``recognize`` call (a pose that comes
    back, e.g. a candidate accepted again after a prune, takes the earlier result): the instances
    are those computed without the memo, pose for pose and score for score, and on this dense
    pile poses do come back."""
    mesh, model = part
    sc = random_bin(mesh, 9, seed=9, spread=0.65, shape=(240, 320), fx=286.0, noise=0.0008)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    params = rec.RecognitionParams(workers=1)
    calls = {"verify": 0, "computed": 0}
    verify, verify_pose = rec._verify, rec._verify_pose

    def counted(*a, **k):
        calls["verify"] += 1
        return verify(*a, **k)

    def computed(*a, **k):
        calls["computed"] += 1
        return verify_pose(*a, **k)

    monkeypatch.setattr(rec, "_verify", counted)
    monkeypatch.setattr(rec, "_verify_pose", computed)
    memo = rec.recognize(model, sc.points, viewpoint=vp, params=params)
    assert memo, "nothing found"
    assert calls["computed"] < calls["verify"], calls
    monkeypatch.setattr(rec, "_pose_memo", lambda *a: None)
    plain = rec.recognize(model, sc.points, viewpoint=vp, params=params)
    assert len(memo) == len(plain)
    for a, b in zip(memo, plain):
        assert np.array_equal(a.T_scene_model, b.T_scene_model) and a.score == b.score and a.rmse == b.rmse

def test_bin_floor_is_the_only_back_plane(part):
    """The support planes that bound the scene at the back (no scene point beyond them) are the
    bin floor only: the tops of the bin walls are support planes too, but the floor and the parts
    lie beyond theirs. A pose reaching more than a sampling step into the floor is implausible;
    one resting on it is not."""
    mesh, model = part
    sc = random_bin(mesh, 5, seed=4, spread=0.7, shape=(240, 320), fx=286.0, noise=0.0008)
    vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
    scene = rec.prepare_scene(sc.points, model, viewpoint=vp)
    assert scene.backs
    floor_z = np.percentile(sc.points[:, 2], 99)      # the camera looks straight down at the floor
    for n, d in scene.backs:                          # (the floor may come as more than one patch)
        assert n @ [0.0, 0.0, -1.0] > 0.999 and abs(-d / n[2] - floor_z) < 0.005
    assert not any(rec._through_back(model, scene, T) for T in sc.poses)
    for depth, through in ((0.5, False), (2.0, True)):
        T = sc.poses[0].copy()
        low = float(((model.dense @ T[:3, :3].T + T[:3, 3]) @ n + d).min())   # its height over the floor
        T[:3, 3] -= (low + depth * model.step) * n
        assert rec._through_back(model, scene, T) == through, f"{depth} steps into the floor"


def test_near_cells_keep_every_point_in_reach():
    """The verification queries the fine scene only for model points in a cell near a scene point
    (``_near_cells``): no point with a scene point within the distance is left out, also just
    inside the distance along any direction; points far from the scene are left out."""
    rng = np.random.default_rng(3)
    scene = np.c_[rng.uniform(-0.2, 0.2, (20000, 2)), rng.normal(0.5, 0.001, 20000)]
    scene[:5000, 2] += 0.1 * scene[:5000, 0]          # a tilted patch among the flat one
    dist = 0.0036
    occupied = rec._near_cells(scene, dist)
    u = rng.normal(size=(20000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = scene[rng.integers(0, len(scene), 20000)] + u * dist * rng.uniform(0.9, 0.99999, (20000, 1))
    q = np.r_[q, scene[:2000] + [0.0, 0.0, 0.05]]     # 5 cm off the surface
    d, _ = cKDTree(scene).query(q, k=1, distance_upper_bound=dist)
    near = rec._may_be_near(occupied, q)
    assert near[d < dist].all()
    assert not near[-2000:].any()
