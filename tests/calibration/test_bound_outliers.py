"""The joint refinement reaches the Cramer-Rao bound of its noise model, and corners that their
view's board pose does not explain are dropped before the solvers see them."""
from __future__ import annotations

import numpy as np

from cellctl.calibration.bound import cramer_rao, expected_norm
from cellctl.calibration.handeye import motion, reprojection_rms, solve_opencv
from cellctl.calibration.refine import intr_vector, project, refine_handeye
from cellctl.calibration.synthetic import DEFAULT_BOARD, projected_observations
from cellctl.calibration.targets import BoardObservation, Detection, board_pose, drop_outlier_corners
from cellctl.geometry import inv_T
from cellctl.calibration.plan import board_views

from conftest import SMALL_INTR


def test_refinement_error_matches_cramer_rao_bound():
    """Monte Carlo over 6 noise draws (same poses): the refinement's rms translation error is
    within a factor of the bound's (a noise-model mismatch or a stuck solver shows as > 1.5x)."""
    mode, seed, n, px = "eye-to-hand", 5, 14, 0.05
    err2, crb = [], None
    for draw in range(6):
        truth, s = projected_observations(mode, n=n, seed=seed, intr=SMALL_INTR, pixel_noise=px, noise_seed=draw)
        objs, imgs, Tbt = ([x[j] for x in s] for j in range(3))
        if crb is None:
            crb = cramer_rao(objs, truth.T_base_tool, mode, truth.X, truth.Y, SMALL_INTR, pixel_sigma=px,
                             robot_sigma_mm=0.1, robot_sigma_deg=0.01)
        obs = []
        for P, uv in zip(objs, imgs):
            det = Detection(np.arange(len(P)), uv, P)
            T, rms = board_pose(det, SMALL_INTR)
            obs.append(BoardObservation(det, T, rms, 0.0))
        M = [motion(T, mode) for T in Tbt]
        sols = solve_opencv(M, [o.T_cam_target for o in obs])
        init = min(sols, key=lambda m: float(np.mean(reprojection_rms(*sols[m], M, obs, SMALL_INTR) ** 2)))
        r = refine_handeye(objs, imgs, Tbt, mode, *sols[init], SMALL_INTR)
        err2.append(float(np.sum((r.X[:3, 3] - truth.X[:3, 3]) ** 2)))
    rms_mm = 1000 * np.sqrt(np.mean(err2))
    bound_mm = 1000 * np.sqrt(np.trace(crb[3:6, 3:6]))
    assert 0.05 < bound_mm < 1.0, bound_mm
    assert 0.5 * bound_mm < rms_mm < 1.5 * bound_mm, (rms_mm, bound_mm)
    assert 0.8 < expected_norm(crb[3:6, 3:6]) / np.sqrt(np.trace(crb[3:6, 3:6])) < 1.0


def test_outlier_corners_dropped_and_good_ones_kept():
    rng = np.random.default_rng(1)
    k = intr_vector(SMALL_INTR)
    P = DEFAULT_BOARD.corner_points()
    dets, planted = [], []
    for i, V in enumerate(board_views(6, DEFAULT_BOARD.center(), distance=(0.45, 0.7), seed=3)):
        Tc = inv_T(V)
        uv = project(P @ Tc[:3, :3].T + Tc[:3, 3], k) + rng.normal(0, 0.03, (len(P), 2))
        bad = rng.choice(len(P), 4, replace=False) if i % 2 == 0 else np.array([], int)
        uv[bad] += rng.choice([-1, 1], (len(bad), 2)) * rng.uniform(0.4, 1.0, (len(bad), 2))
        planted.append(set(bad.tolist()))
        dets.append(Detection(np.arange(len(P)), uv, P))
    out, dropped = drop_outlier_corners(dets + [None], SMALL_INTR)
    assert out[-1] is None and dropped[-1] == 0
    for d, o, bad, nd in zip(dets, out, planted, dropped):
        gone = set(d.ids.tolist()) - set(o.ids.tolist())
        assert gone == bad and nd == len(bad), (gone, bad)
        assert len(o.object_points) == len(o.image_points) == o.count
