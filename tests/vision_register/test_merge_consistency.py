"""merge-views: spanning tree, loop-closure check and free-space check of the pairwise edges."""
from __future__ import annotations

import json

import numpy as np
from conftest import pose_error
from scipy.spatial.transform import Rotation

from cellctl.cli import main
from cellctl.commands import merge_views as MV
from cellctl.frame import Intrinsics
from cellctl.vision import io
from cellctl.vision import models as Mo


def _T(rotvec_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def test_each_view_posed_by_its_best_edge_and_a_flipped_loop_edge_left_out():
    rng = np.random.default_rng(1)
    G = [np.eye(4)] + [_T(rng.uniform(-60, 60, 3), rng.uniform(-0.1, 0.1, 3)) for _ in range(3)]

    def edge(s, t, fit, T=None):
        return {"source": s, "target": t, "fitness": fit, "used": True,
                "T": np.linalg.inv(G[t]) @ G[s] if T is None else T}

    flipped = np.linalg.inv(G[0]) @ G[3] @ _T((0, 0, 180), (0, 0, 0))
    # view 3 fits view 2 best, but view 2 is only posed after view 3's poor flipped edge to view 0 is seen
    edges = [edge(1, 0, 0.80), edge(2, 0, 0.61), edge(3, 0, 0.37, flipped), edge(2, 1, 0.77), edge(3, 2, 0.92)]
    poses = MV._spanning_tree_poses(4, edges)
    for k in range(4):
        # compared entry by entry (an angle from arccos near 1 is only good to about 1e-6 deg)
        assert np.max(np.abs(poses[k] - G[k])) < 1e-9, k
    pts = rng.uniform(-0.05, 0.05, (500, 3))
    bad = [e for e in edges if MV._loop_inconsistent(poses, e, [pts] * 4, 0.005)]
    assert [(e["source"], e["target"]) for e in bad] == [(3, 0)]
    assert edges[2]["inconsistent"] and not edges[2]["used"] and edges[1]["used"]


def _views(mesh, eyes):
    intr = Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)
    out = []
    for k, eye in enumerate(eyes):
        T_wc = Mo._look_at(eye, (0.0, 0.0, 0.03))
        pts, _ = Mo.render_scan([(mesh, np.eye(4))], np.linalg.inv(T_wc), intr, noise_sigma=0.0003, seed=k)
        out.append((pts, T_wc))
    return out


def test_a_pair_that_puts_a_view_in_the_other_cameras_free_space_is_refused():
    from cellctl.vision.io import to_o3d
    from cellctl.vision.preprocess import estimate_normals, voxel_down

    (ps, Ts), (pt, Tt) = _views(Mo.l_bracket(), [(0.35, -0.1, 0.3), (0.1, 0.35, 0.3)])
    v = 0.004
    cs, ct = (estimate_normals(voxel_down(to_o3d(p), v / 2), v, orient="none") for p in (ps, pt))
    T_t_s = np.linalg.inv(Tt) @ Ts
    assert MV._pair_violation(cs, ct, ps, pt, T_t_s, v) < 0.02
    # the same pair 3 cm nearer camera t: view s would hide the surface camera t saw
    assert MV._pair_violation(cs, ct, ps, pt, _T((0, 0, 0), (0, 0, -0.03)) @ T_t_s, v) > 0.5


def test_three_rendered_views_in_camera_frames_merge_with_every_pair_used(tmp_path, capsys):
    views = _views(Mo.l_bracket(), [(0.35, -0.1, 0.3), (0.3, 0.2, 0.3), (0.1, 0.35, 0.3)])
    for k, (p, _) in enumerate(views):
        io.write_cloud(tmp_path / f"v{k}.pcd", p)
    rc = main(["merge-views", *(str(tmp_path / f"v{k}.pcd") for k in range(3)), "--out", str(tmp_path / "m.ply"),
               "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    res = json.loads(out)
    for k in (1, 2):
        ang, dist = pose_error(res["T_model_view"][k], np.linalg.inv(views[0][1]) @ views[k][1])
        assert ang < 1.0 and dist < 0.005, (k, ang, dist)
    assert not any(e["inconsistent"] for e in res["edges"])
