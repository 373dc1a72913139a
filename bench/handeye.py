"""Hand-eye accuracy benchmark on synthetic datasets with known truth.

Photographic rendering (board texture through a distorted camera, optical blur, sensor noise,
uneven lighting, contrast spread, partial views), robot repeatability noise (0.1 mm / 0.01 deg
by default), eye-in-hand and eye-to-hand, 12-25 samples, with and without given intrinsics.
Prints the rotation / translation error of every OpenCV method and of the joint refinement,
and the ratio of the refined mean translation error to the best single OpenCV method's (the
method with the lowest mean over the datasets), besides the harder per-dataset-best baseline;
also the error the refinement's own covariance predicts, CPU and wall time and the load average.

    OMP_NUM_THREADS=1 .venv/bin/python bench/handeye.py [--datasets 8] [--small] [--partial-views 0.3]

--monte-carlo DRAWS checks the refinement against the Cramer-Rao bound: per dataset (same set-up
and poses), DRAWS new draws of robot and corner noise (projected corners, --projected PX, default
0.03 px), every OpenCV method and the refinement (also started from the truth, and with the true
pixel sigma and no robust loss), against the bound of the full model (calibration.bound).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time

import numpy as np

from cellctl.calibration.bound import cramer_rao, expected_norm
from cellctl.calibration.dataset import load_dataset
from cellctl.calibration.handeye import calibrate_handeye, motion, names_for, reprojection_rms, solve_opencv
from cellctl.calibration.refine import refine_handeye
from cellctl.calibration.synthetic import (DEFAULT_INTRINSICS, make_synthetic_dataset, projected_observations,
                                           transform_error)
from cellctl.calibration.targets import BoardObservation, Detection, board_pose
from cellctl.frame import Intrinsics


def _projected_board_poses(samples, intr: Intrinsics) -> list[BoardObservation]:
    """Board pose by PnP of every (object points, image points, robot pose) sample."""
    obs = []
    for P, uv, _T in samples:
        det = Detection(np.arange(len(P)), uv, P)
        T, rms = board_pose(det, intr)
        obs.append(BoardObservation(det, T, rms, 0.0))
    return obs


def solve_projected(mode: str, n: int, seed: int, intr: Intrinsics, args) -> tuple[dict, dict, int, int]:
    """The same solvers on projected corners (no rendering): (errors per method, uncertainty,
    samples, partial views). Initial guess for the refinement as in calibrate_handeye (the OpenCV
    solution with the lowest reprojection error)."""
    truth, samples = projected_observations(mode, n=n, seed=seed, intr=intr, pixel_noise=args.projected,
                                            robot_noise_mm=args.robot_noise_mm, robot_noise_deg=args.robot_noise_deg,
                                            partial_views=args.partial_views)
    obs = _projected_board_poses(samples, intr)
    M = [motion(T, mode) for _P, _uv, T in samples]
    sols = solve_opencv(M, [o.T_cam_target for o in obs])
    init = min(sols, key=lambda m: float(np.sqrt(np.mean(reprojection_rms(*sols[m], M, obs, intr) ** 2))))
    ref = refine_handeye([P for P, _uv, _T in samples], [uv for _P, uv, _T in samples], [T for _P, _uv, T in samples],
                         mode, *sols[init], intr, robot_sigma_mm=max(args.robot_noise_mm, 0.02),
                         robot_sigma_deg=max(args.robot_noise_deg, 0.002))
    errs = {m: transform_error(X, truth.X) for m, (X, _Y) in sols.items()}
    errs["refined"] = transform_error(ref.X, truth.X)
    _r, t = ref.sigma_X()
    return errs, {"translation_mm_total": float(np.linalg.norm(t))}, len(samples), len(truth.partial)


def monte_carlo(args, intr: Intrinsics) -> int:
    """Monte Carlo over noise draws vs the Cramer-Rao bound (see the module docstring)."""
    px = 0.03 if args.projected is None else args.projected
    t_all, c_all = time.time(), time.process_time()
    rs, rd = max(args.robot_noise_mm, 0.02), max(args.robot_noise_deg, 0.002)
    summary = []
    print(f"Monte Carlo, {args.monte_carlo} noise draws per dataset, projected corners + {px} px, robot noise "
          f"{args.robot_noise_mm} mm / {args.robot_noise_deg} deg; mean |translation error| mm (rms), mean rotation "
          "error deg")
    for k in range(args.datasets):
        seed = args.seed + k
        rng = np.random.default_rng(seed)
        mode = ("eye-in-hand", "eye-to-hand")[k % 2]
        n = int(rng.integers(12, 26))
        errs: dict[str, list] = {}
        crb = None
        for d in range(args.monte_carlo):
            truth, samples = projected_observations(mode, n=n, seed=seed, intr=intr, pixel_noise=px,
                                                    robot_noise_mm=args.robot_noise_mm,
                                                    robot_noise_deg=args.robot_noise_deg,
                                                    partial_views=args.partial_views, noise_seed=d)
            objs, imgs, Tbt = ([s[j] for s in samples] for j in range(3))
            if crb is None:
                crb = cramer_rao(objs, truth.T_base_tool, mode, truth.X, truth.Y, intr, pixel_sigma=max(px, 1e-3),
                                 robot_sigma_mm=max(args.robot_noise_mm, 1e-4),
                                 robot_sigma_deg=max(args.robot_noise_deg, 1e-5))
            obs = _projected_board_poses(samples, intr)
            M = [motion(T, mode) for T in Tbt]
            sols = solve_opencv(M, [o.T_cam_target for o in obs])
            init = min(sols, key=lambda m: float(np.sqrt(np.mean(reprojection_rms(*sols[m], M, obs, intr) ** 2))))
            runs = {"refined": refine_handeye(objs, imgs, Tbt, mode, *sols[init], intr, robot_sigma_mm=rs,
                                              robot_sigma_deg=rd),
                    "from truth": refine_handeye(objs, imgs, Tbt, mode, truth.X, truth.Y, intr, robot_sigma_mm=rs,
                                                 robot_sigma_deg=rd),
                    "ML true sigma": refine_handeye(objs, imgs, Tbt, mode, *sols[init], intr, robot_sigma_mm=rs,
                                                    robot_sigma_deg=rd, pixel_sigma=max(px, 1e-3), huber=1e6)}
            for m, (X, _Y) in sols.items():
                errs.setdefault(m, []).append(transform_error(X, truth.X))
            for m, r in runs.items():
                errs.setdefault(m, []).append(transform_error(r.X, truth.X))
        e_t = {m: np.array([e[1] for e in v]) for m, v in errs.items()}
        e_r = {m: np.array([e[0] for e in v]) for m, v in errs.items()}
        bound_t = 1000 * expected_norm(crb[3:6, 3:6])
        bound_r = np.degrees(expected_norm(crb[0:3, 0:3]))
        cv = [m for m in e_t if m in ("tsai", "park", "horaud", "andreff", "daniilidis", "rwhe_shah", "rwhe_li")]
        best = min(cv, key=lambda m: e_t[m].mean())
        summary.append({"mode": mode, "n": n, "t": {m: v.mean() for m, v in e_t.items()}, "bound_t": bound_t, "draws": e_t,
                        "bound_r": bound_r, "r": {m: v.mean() for m, v in e_r.items()}, "best": best})
        print(f"\ndataset {k}: {mode}, {n} samples; Cramer-Rao E|t| {bound_t:.4f} mm (sqrt trace "
              f"{1000 * np.sqrt(np.trace(crb[3:6, 3:6])):.4f}), E|r| {bound_r:.5f} deg")
        for m in e_t:
            print(f"  {m:14s} {e_t[m].mean():.4f} mm ({np.sqrt(np.mean(e_t[m] ** 2)):.4f})  {e_r[m].mean():.5f} deg   "
                  f"/ bound {e_t[m].mean() / bound_t:.2f}")
        print(f"  best OpenCV here: {best}; bound / best {bound_t / e_t[best].mean():.2f}, refined / best "
              f"{e_t['refined'].mean() / e_t[best].mean():.2f}")
    methods = list(summary[0]["t"])
    mean_t = {m: float(np.mean([s["t"][m] for s in summary])) for m in methods}
    single = min((m for m in methods if m in ("tsai", "park", "horaud", "andreff", "daniilidis", "rwhe_shah",
                                              "rwhe_li")), key=mean_t.get)
    b = float(np.mean([s["bound_t"] for s in summary]))
    print(f"\nover {len(summary)} datasets, mean translation error (mm): "
          + ", ".join(f"{m} {mean_t[m]:.4f}" for m in methods) + f"; Cramer-Rao {b:.4f}")
    print(f"best single OpenCV method {single} {mean_t[single]:.4f} mm; refined / it {mean_t['refined'] / mean_t[single]:.2f}; "
          f"bound / it {b / mean_t[single]:.2f} (no unbiased estimator gets below this ratio in expectation); "
          f"refined / bound {mean_t['refined'] / b:.2f}")
    # the benchmark's own statistic (one noise draw per dataset, the best single method picked
    # after the fact) is itself random: its distribution over the draws above
    cvm = [m for m in methods if m in ("tsai", "park", "horaud", "andreff", "daniilidis", "rwhe_shah", "rwhe_li")]
    rng = np.random.default_rng(0)
    stat = []
    for _ in range(4000):
        pick = [int(rng.integers(0, len(s["draws"]["refined"]))) for s in summary]
        mean = {m: np.mean([s["draws"][m][j] for s, j in zip(summary, pick)]) for m in cvm + ["refined"]}
        stat.append(mean["refined"] / min(mean[m] for m in cvm))
    stat = np.array(stat)
    print(f"one draw per dataset, as bench/handeye.py runs it: ratio median {np.median(stat):.2f}, 10-90 % "
          f"{np.percentile(stat, 10):.2f}-{np.percentile(stat, 90):.2f}, P(ratio <= 0.8) {np.mean(stat <= 0.8):.2f}")
    la = os.getloadavg()
    print(f"total {time.time() - t_all:.0f} s wall / {time.process_time() - c_all:.0f} s CPU; load average "
          f"{la[0]:.1f} {la[1]:.1f} {la[2]:.1f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=int, default=8, help="number of synthetic datasets")
    ap.add_argument("--small", action="store_true", help="640 x 480 camera instead of 1280 x 960")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--robot-noise-mm", type=float, default=0.1)
    ap.add_argument("--robot-noise-deg", type=float, default=0.01)
    ap.add_argument("--partial-views", type=float, default=0.3,
                    help="fraction of samples with the board partly outside the image")
    ap.add_argument("--projected", type=float, default=None, metavar="PX",
                    help="no rendering: corners by exact projection plus PX px (per coordinate) of Gaussian "
                         "noise (fast; for many datasets, to see the methods' expected errors)")
    ap.add_argument("--monte-carlo", type=int, default=0, metavar="DRAWS",
                    help="Monte Carlo over DRAWS noise draws per dataset against the Cramer-Rao bound")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    intr = DEFAULT_INTRINSICS
    if args.small:
        intr = Intrinsics(640, 480, 575.0, 574.0, 322.0, 239.0, intr.dist)
    if args.monte_carlo > 0:
        return monte_carlo(args, intr)
    rows = []
    t_all, c_all = time.time(), time.process_time()
    for k in range(args.datasets):
        seed = args.seed + k
        rng = np.random.default_rng(seed)
        mode = ("eye-in-hand", "eye-to-hand")[k % 2]
        given = (k // 2) % 2 == 0
        n = int(rng.integers(12, 26))
        if args.projected is not None:
            c1 = time.process_time()
            t1 = time.time()
            errs, unc, used, partial = solve_projected(mode, n, seed, intr, args)
            cv = {m: e for m, e in errs.items() if m != "refined"}
            rows.append({"k": k, "mode": mode, "given": True, "n": n, "used": used, "errs": errs,
                         "best": min(cv, key=lambda m: cv[m][1]), "unc": unc, "t_gen": 0.0,
                         "t_cal": time.time() - t1, "c_cal": time.process_time() - c1, "partial": partial})
            continue
        with tempfile.TemporaryDirectory() as d:
            t0 = time.time()
            truth = make_synthetic_dataset(d, mode, n=n, seed=seed, intr=intr, write_intrinsics_file=given,
                                           robot_noise_mm=args.robot_noise_mm, robot_noise_deg=args.robot_noise_deg,
                                           partial_views=args.partial_views)
            t1, c1 = time.time(), time.process_time()
            he = calibrate_handeye(load_dataset(d), mode, robot_sigma_mm=max(args.robot_noise_mm, 0.02),
                                   robot_sigma_deg=max(args.robot_noise_deg, 0.002))
            t2, c2 = time.time(), time.process_time()
        xn = names_for(mode)[0]
        errs = {m: transform_error(np.asarray(v[xn]), truth.X) for m, v in he.per_method.items()}
        cv = {m: e for m, e in errs.items() if m != "refined"}
        best = min(cv, key=lambda m: cv[m][1])
        rows.append({"k": k, "mode": mode, "given": given, "n": n, "used": he.samples_used, "errs": errs,
                     "best": best, "unc": he.uncertainty, "t_gen": t1 - t0, "t_cal": t2 - t1, "c_cal": c2 - c1,
                     "partial": len(truth.partial)})
        print(f"dataset {k}: {mode}, {n} samples ({he.samples_used} used, {len(truth.partial)} partial views), "
              f"intrinsics {'given' if given else 'calibrated'}; render {t1 - t0:.1f} s, solve {t2 - t1:.1f} s "
              f"wall / {c2 - c1:.1f} s CPU", file=sys.stderr)
        for rj in he.rejected:
            print(f"  rejected {rj['sample']}: {'; '.join(rj['reasons'])}", file=sys.stderr)

    methods = list(rows[0]["errs"])
    print(f"\nHand-eye error vs truth ({'640x480' if args.small else '1280x960'} camera, "
          f"{'rendered images' if args.projected is None else f'projected corners + {args.projected} px noise'}, robot noise "
          f"{args.robot_noise_mm} mm / {args.robot_noise_deg} deg, {args.partial_views:.0%} partial views); "
          "rotation deg / translation mm")
    head = f"{'#':>2} {'mode':11s} {'K':4s} {'n':>3} {'pv':>2}  " + "  ".join(f"{m:>15s}" for m in methods) + "  ratio  sigma(mm)"
    print(head)
    ratios = []
    for r in rows:
        e = r["errs"]
        ratio = e["refined"][1] / max(e[r["best"]][1], 1e-9)
        ratios.append(ratio)
        cells = "  ".join(f"{e[m][0]:6.3f}/{e[m][1]:7.3f}" for m in methods)
        print(f"{r['k']:>2} {r['mode']:11s} {'giv' if r['given'] else 'cal':4s} {r['n']:>3} {r['partial']:>2}  {cells}  {ratio:5.2f}  "
              f"{r['unc']['translation_mm_total']:.3f}")
    ref_t = np.array([r["errs"]["refined"][1] for r in rows])
    ref_r = np.array([r["errs"]["refined"][0] for r in rows])
    best_t = np.array([r["errs"][r["best"]][1] for r in rows])
    print(f"\nrefined: rotation max {ref_r.max():.4f} deg (target <= 0.05), translation max {ref_t.max():.3f} mm "
          f"(target <= 0.5)")
    mean_t = {m: float(np.mean([r["errs"][m][1] for r in rows])) for m in methods}
    single = min((m for m in methods if m != "refined"), key=mean_t.get)
    print(f"translation: refined mean {ref_t.mean():.3f} mm vs best single OpenCV method ({single}) mean "
          f"{mean_t[single]:.3f} mm: ratio {ref_t.mean() / mean_t[single]:.2f} (target <= 0.8)")
    print(f"  per-dataset best OpenCV method (chosen with the truth) mean {best_t.mean():.3f} mm; ratio of means "
          f"{ref_t.mean() / best_t.mean():.2f}, mean of ratios {np.mean(ratios):.2f}")
    sig = np.array([r["unc"]["translation_mm_total"] for r in rows])
    print(f"  the refinement's own uncertainty (0.92 x mean 1-sigma total) predicts a mean translation error "
          f"of about {0.92 * sig.mean():.3f} mm")
    for m in methods:
        print(f"  {m:12s} mean rotation {np.mean([r['errs'][m][0] for r in rows]):.4f} deg, "
              f"mean translation {mean_t[m]:.3f} mm")
    for mode in ("eye-in-hand", "eye-to-hand"):
        sub = [r for r in rows if r["mode"] == mode]
        if not sub:
            continue
        mt = {m: float(np.mean([r["errs"][m][1] for r in sub])) for m in methods}
        mr = {m: float(np.mean([r["errs"][m][0] for r in sub])) for m in methods}
        b = min((m for m in methods if m != "refined"), key=mt.get)
        print(f"{mode} ({len(sub)} datasets), mean rotation deg / translation mm: "
              + ", ".join(f"{m} {mr[m]:.4f}/{mt[m]:.3f}" for m in methods)
              + f"; ratio refined / {b} {mt['refined'] / mt[b]:.2f}")
    la = os.getloadavg()
    print(f"solve: {sum(r['t_cal'] for r in rows):.0f} s wall / {sum(r['c_cal'] for r in rows):.0f} s CPU; "
          f"load average {la[0]:.1f} {la[1]:.1f} {la[2]:.1f}")
    print(f"total {time.time() - t_all:.0f} s wall / {time.process_time() - c_all:.0f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
