"""Hand-eye accuracy benchmark on synthetic datasets with known truth.

Photographic rendering (board texture through a distorted camera, optical blur, sensor noise,
uneven lighting, contrast spread, partial views), robot repeatability noise (0.1 mm / 0.01 deg
by default), eye-in-hand and eye-to-hand, 12-25 samples, with and without given intrinsics.
Prints the rotation / translation error of every OpenCV method and of the joint refinement,
and the ratio of the refined translation error to the best OpenCV method's.

    .venv/bin/python bench/handeye.py [--datasets 8] [--small]
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time

import numpy as np

from cellctl.calibration.dataset import load_dataset
from cellctl.calibration.handeye import calibrate_handeye, names_for
from cellctl.calibration.synthetic import DEFAULT_INTRINSICS, make_synthetic_dataset, transform_error
from cellctl.frame import Intrinsics


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=int, default=8, help="number of synthetic datasets")
    ap.add_argument("--small", action="store_true", help="640 x 480 camera instead of 1280 x 960")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--robot-noise-mm", type=float, default=0.1)
    ap.add_argument("--robot-noise-deg", type=float, default=0.01)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    intr = DEFAULT_INTRINSICS
    if args.small:
        intr = Intrinsics(640, 480, 575.0, 574.0, 322.0, 239.0, intr.dist)
    rows = []
    t_all = time.time()
    for k in range(args.datasets):
        seed = args.seed + k
        rng = np.random.default_rng(seed)
        mode = ("eye-in-hand", "eye-to-hand")[k % 2]
        given = (k // 2) % 2 == 0
        n = int(rng.integers(12, 26))
        with tempfile.TemporaryDirectory() as d:
            t0 = time.time()
            truth = make_synthetic_dataset(d, mode, n=n, seed=seed, intr=intr, write_intrinsics_file=given,
                                           robot_noise_mm=args.robot_noise_mm, robot_noise_deg=args.robot_noise_deg)
            t1 = time.time()
            he = calibrate_handeye(load_dataset(d), mode, robot_sigma_mm=max(args.robot_noise_mm, 0.02),
                                   robot_sigma_deg=max(args.robot_noise_deg, 0.002))
            t2 = time.time()
        xn = names_for(mode)[0]
        errs = {m: transform_error(np.asarray(v[xn]), truth.X) for m, v in he.per_method.items()}
        cv = {m: e for m, e in errs.items() if m != "refined"}
        best = min(cv, key=lambda m: cv[m][1])
        rows.append({"k": k, "mode": mode, "given": given, "n": n, "used": he.samples_used, "errs": errs,
                     "best": best, "unc": he.uncertainty, "t_gen": t1 - t0, "t_cal": t2 - t1})
        print(f"dataset {k}: {mode}, {n} samples ({he.samples_used} used), intrinsics "
              f"{'given' if given else 'calibrated'}; render {t1 - t0:.1f} s, solve {t2 - t1:.1f} s", file=sys.stderr)
        for rj in he.rejected:
            print(f"  rejected {rj['sample']}: {'; '.join(rj['reasons'])}", file=sys.stderr)

    methods = list(rows[0]["errs"])
    print(f"\nHand-eye error vs truth ({'640x480' if args.small else '1280x960'} camera, robot noise "
          f"{args.robot_noise_mm} mm / {args.robot_noise_deg} deg); rotation deg / translation mm")
    head = f"{'#':>2} {'mode':11s} {'K':4s} {'n':>3}  " + "  ".join(f"{m:>15s}" for m in methods) + "  ratio  sigma(mm)"
    print(head)
    ratios = []
    for r in rows:
        e = r["errs"]
        ratio = e["refined"][1] / max(e[r["best"]][1], 1e-9)
        ratios.append(ratio)
        cells = "  ".join(f"{e[m][0]:6.3f}/{e[m][1]:7.3f}" for m in methods)
        print(f"{r['k']:>2} {r['mode']:11s} {'giv' if r['given'] else 'cal':4s} {r['n']:>3}  {cells}  {ratio:5.2f}  "
              f"{r['unc']['translation_mm_total']:.3f}")
    ref_t = np.array([r["errs"]["refined"][1] for r in rows])
    ref_r = np.array([r["errs"]["refined"][0] for r in rows])
    best_t = np.array([r["errs"][r["best"]][1] for r in rows])
    print(f"\nrefined: rotation max {ref_r.max():.4f} deg (target <= 0.05), translation max {ref_t.max():.3f} mm "
          f"(target <= 0.5)")
    print(f"translation: refined mean {ref_t.mean():.3f} mm vs best OpenCV (per dataset, chosen with truth) mean "
          f"{best_t.mean():.3f} mm; ratio of means {ref_t.mean() / best_t.mean():.2f}, mean of ratios "
          f"{np.mean(ratios):.2f} (target <= 0.8)")
    for m in methods:
        print(f"  {m:12s} mean rotation {np.mean([r['errs'][m][0] for r in rows]):.4f} deg, "
              f"mean translation {np.mean([r['errs'][m][1] for r in rows]):.3f} mm")
    print(f"total {time.time() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
