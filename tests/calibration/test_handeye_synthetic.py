"""Hand-eye on synthetic data with known truth: both modes, refinement vs OpenCV, bad samples."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from cellctl.calibration.dataset import load_dataset
from cellctl.calibration.handeye import calibrate_handeye, motion, solve_opencv
from cellctl.calibration.plan import board_views
from cellctl.calibration.refine import intr_vector, project, refine_handeye
from cellctl.calibration.synthetic import DEFAULT_BOARD, _noisy, make_synthetic_dataset, transform_error
from cellctl.geometry import inv_T, make_T

from conftest import SMALL_INTR


def test_eye_in_hand_recovers_truth(eih_dataset):
    d, truth = eih_dataset
    he = calibrate_handeye(load_dataset(d), "eye-in-hand")
    rot, tr = transform_error(he.X, truth.X)
    assert rot < 0.1 and tr < 0.6, (rot, tr)
    assert transform_error(he.Y, truth.Y)[1] < 1.0
    assert he.samples_used == 12 and not he.rejected
    assert set(he.per_method) >= {"tsai", "park", "horaud", "andreff", "daniilidis", "rwhe_shah", "rwhe_li", "refined"}
    # the stated uncertainty is of the size of the actual error (not 10x off either way)
    assert 0.02 < he.uncertainty["translation_mm_total"] < 2.0


def test_eye_to_hand_with_intrinsics_from_images(eth_dataset):
    d, truth = eth_dataset
    he = calibrate_handeye(load_dataset(d), "eye-to-hand")
    assert he.intrinsics_source.startswith("calibrated")
    rot, tr = transform_error(he.X, truth.X)
    assert rot < 0.1 and tr < 0.8, (rot, tr)
    assert abs(he.intrinsics.fx - SMALL_INTR.fx) / SMALL_INTR.fx < 0.005
    # 14 views: k3 held at 0 by the intrinsic calibration and by the joint refinement alike (a
    # free k3 from few views ran to -2.7 on an 8-view set and went into the stored intrinsics)
    assert he.samples_used < 15 and he.intrinsics.dist[4] == 0.0


def _projected_trials(mode, trials, pixel_noise, robot_mm):
    """Corner observations by projection (no rendering): errors of each method vs truth."""
    rot = lambda rv: cv2.Rodrigues(np.asarray(rv, float))[0]
    if mode == "eye-in-hand":
        X, Y = make_T(rot([0.02, -0.03, 1.57]), [0.045, -0.012, 0.065]), make_T(rot([np.pi, 0, 0.3]), [0.55, -0.12, 0.02])
    else:
        X, Y = make_T(rot([np.pi - 0.35, 0.1, 0.2]), [0.65, 0.05, 1.15]), make_T(rot([0.03, 0.02, 0.4]), [0.01, -0.02, 0.09])
    K, D, k = SMALL_INTR.K(), np.asarray(SMALL_INTR.dist), intr_vector(SMALL_INTR)
    P = DEFAULT_BOARD.corner_points()
    errs: dict[str, list] = {}
    for trial in range(trials):
        rng = np.random.default_rng(trial)
        objs, imgs, Tbt, C = [], [], [], []
        for V in board_views(15, DEFAULT_BOARD.center(), distance=(0.45, 0.75), seed=trial + 7):
            T = Y @ V @ inv_T(X) if mode == "eye-in-hand" else X @ inv_T(V) @ inv_T(Y)
            Tc = inv_T(X) @ motion(T, mode) @ Y
            uv = project(P @ Tc[:3, :3].T + Tc[:3, 3], k) + rng.normal(0, pixel_noise, (len(P), 2))
            objs.append(P)
            imgs.append(uv)
            Tbt.append(_noisy(T, rng, robot_mm / 1000, np.radians(robot_mm / 10)))
            _ok, rv, tv = cv2.solvePnP(P, uv, K, D, flags=cv2.SOLVEPNP_IPPE)
            rv, tv = cv2.solvePnPRefineLM(P, uv, K, D, rv, tv)
            C.append(make_T(cv2.Rodrigues(rv)[0], tv.ravel()))
        sols = solve_opencv([motion(T, mode) for T in Tbt], C)
        for m, (Xs, _Ys) in sols.items():
            errs.setdefault(m, []).append(transform_error(Xs, X))
        r = refine_handeye(objs, imgs, Tbt, mode, *sols["tsai"], SMALL_INTR, robot_sigma_mm=robot_mm,
                           robot_sigma_deg=robot_mm / 10)
        errs.setdefault("refined", []).append(transform_error(r.X, X))
    return {m: np.mean(v, axis=0) for m, v in errs.items()}


@pytest.mark.parametrize("mode", ["eye-in-hand", "eye-to-hand"])
def test_refinement_beats_best_opencv_method(mode):
    mean = _projected_trials(mode, trials=3, pixel_noise=0.3, robot_mm=0.1)
    cv_best_t = min(v[1] for m, v in mean.items() if m != "refined")
    cv_best_r = min(v[0] for m, v in mean.items() if m != "refined")
    # mean translation error at most 0.8x the best OpenCV method's (chosen with the truth), rotation no worse
    assert mean["refined"][1] <= 0.8 * cv_best_t, mean
    assert mean["refined"][0] <= cv_best_r, mean


def test_bad_samples_rejected_with_reasons(tmp_path):
    truth = make_synthetic_dataset(tmp_path, "eye-in-hand", n=10, seed=11, intr=SMALL_INTR,
                                   bad_samples={2: "blur", 5: "edge-on", 7: "no-board"})
    he = calibrate_handeye(load_dataset(tmp_path), "eye-in-hand")
    reasons = {r["sample"]: " ".join(r["reasons"]) for r in he.rejected}
    assert "motion blur" in reasons.get("s02", ""), reasons
    assert "edge-on" in reasons.get("s05", "") or "too few corners" in reasons.get("s05", "") \
        or "not found" in reasons.get("s05", ""), reasons
    assert "board not found" in reasons.get("s07", ""), reasons
    assert he.samples_used == 7
    assert transform_error(he.X, truth.X)[1] < 1.0
