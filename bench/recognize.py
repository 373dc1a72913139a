"""Benchmark of multi-instance recognition: recall / precision / pose error / time.

Scenes: the real PCL tabletop scene (milk carton, ground truth identity) under random rigid
transforms, and synthetic bins (3-12 ray-cast instances with occlusion and depth noise) of a
CAD-like part, LM-O models and the Stanford bunny. Methods, run in the same process:
  ours       cellctl.vision.recognize (PPF voting + verification + ICP)
  ours+fpfh  the same with FPFH/geometric-consistency hypotheses added
  ransac     Open3D FPFH + RANSAC + ICP, repeated with removal of the found instance's points
  cv-ppf     OpenCV ppf_match_3d detector + ICP, its top-K poses with K = true instance count (an oracle)
  base       a previous revision of recognize.py given by --baseline FILE (same scenes, same process,
             its own prepared model; --baseline-ppf FILE gives it that revision's recognize_ppf.py)
An instance is correct when its pose is within the strict (2 deg, 1% of diameter) or loose
(5 deg, 5% of diameter) tolerance of an unmatched ground-truth instance; recall counts instances
at least 50% visible. Timed (wall and CPU): one ``recognize`` call per scene, i.e. scene sampling,
normals, support planes, voting, refinement and verification; the model's preparation
(``prepare_model(...).warm()``) is done once per model, as for a user running many scenes, and not
timed. ``--heldout``: scenes never used for tuning. ``--critical-path``: the critical-path estimate on
``--workers`` threads (CPU of the serial part plus the 2-thread schedule of the parallel work).
``--count-work``: ICP calls, verifications and vote rounds per scene (independent of the load).
Run: .venv/bin/python bench/recognize.py [--quick] [--out docs/recognition_bench.md]
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def rot_err(Ra, Rb):
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def match(found, truth, centre, diam, visible):
    """Greedy matching of found poses to truth. Returns dict of counts and errors."""
    used = set()
    res = {"tp_strict": 0, "tp_loose": 0, "fp": 0, "rot": [], "dist": []}
    hits_strict, hits_loose = set(), set()
    for T in found:
        c = T[:3, :3] @ centre + T[:3, 3]
        best, bk = None, -1
        for k, G in enumerate(truth):
            if k in used:
                continue
            d = np.linalg.norm(c - (G[:3, :3] @ centre + G[:3, 3]))
            r = rot_err(T[:3, :3], G[:3, :3])
            if d < 0.05 * diam and r < 5.0 and (best is None or d < best[0]):
                best, bk = (d, r), k
        if bk < 0:
            res["fp"] += 1
            continue
        used.add(bk)
        hits_loose.add(bk)
        if best[0] < 0.01 * diam and best[1] < 2.0:
            hits_strict.add(bk)
        res["rot"].append(best[1])
        res["dist"].append(best[0] / diam)
    want = {k for k, v in enumerate(visible) if v >= 0.5}
    res["n_want"] = len(want)
    res["tp_strict"] = len(hits_strict & want)
    res["tp_loose"] = len(hits_loose & want)
    res["n_found"] = len(found)
    res["correct_found"] = len(hits_loose)
    return res


# ---------------------------------------------------------------- methods
def run_ours(model, pts, vp, methods=("ppf",), max_instances=15, rec=None, workers=2):
    if rec is None:
        from cellctl.vision import recognize as rec

    params = rec.RecognitionParams(methods=methods, max_instances=max_instances, workers=workers)
    t = time.perf_counter()
    found = rec.recognize(model, pts, params=params, viewpoint=vp)
    return [i.T_scene_model for i in found], time.perf_counter() - t


def critical_path(model, pts, vp, rec=None, workers=2):
    """(CPU of the calling thread, critical-path estimate) in seconds of one ``recognize`` call:
    the work handed to ``rec._map`` is run item by item on the calling thread and timed
    (``time.thread_time``), then replaced by its greedy ``workers``-thread schedule (the order
    ``ThreadPoolExecutor.map`` hands items out). Work a module runs on other threads by itself
    (the scene preparation's verification set) is assumed hidden behind the calling thread."""
    import heapq

    if rec is None:
        from cellctl.vision import recognize as rec
    orig, spans = rec._map, []

    def timed_map(fn, items, _workers):
        times = []

        def one(x):
            t0 = time.thread_time()
            r = fn(x)
            times.append(time.thread_time() - t0)
            return r

        out = orig(one, items, 1)
        free = [0.0] * max(1, workers)
        for t in times:
            heapq.heappush(free, heapq.heappop(free) + t)
        spans.append((sum(times), max(free)))
        return out

    rec._map = timed_map
    try:
        t0 = time.thread_time()
        run_ours(model, pts, vp, rec=rec, workers=workers)
        cpu = time.thread_time() - t0
    finally:
        rec._map = orig
    return cpu, cpu - sum(a for a, _ in spans) + sum(b for _, b in spans)


_WORK = (("_icp_stage", "icp"), ("_refine_fine", "icp"), ("_verify", "verify"), ("_hypotheses_ppf", "votes"))
# the steps that compute a pose's final ICP / verification (a module without them computes every call)
_RUN = (("_refine_fine_pose", "_refine_fine", "icp_run"), ("_icp_stage", None, "icp_run"),
        ("_verify_pose", "_verify", "verify_run"))


def count_work(rec):
    """Wrap ``rec``'s ICP calls (hypothesis stages and the final ICP), verifications and PPF vote
    rounds with counters; returns the counter dict (reset it per scene). The counts do not depend
    on the machine's load, so they compare two revisions' work where timings scatter. ``icp_run``
    / ``verify_run`` count the calls that computed (a call whose pose was refined or verified before
    in the same ``recognize`` call takes the earlier result)."""
    cnt = {k: 0 for _, k in _WORK}
    cnt.update(icp_run=0, verify_run=0)
    wrap = [(name, key) for name, key in _WORK]
    for name, alt, key in _RUN:
        wrap.append((name if hasattr(rec, name) else alt, key))
    for name, key in wrap:
        if name is None:
            continue
        orig = getattr(rec, name)

        def wrapped(*a, _orig=orig, _key=key, **k):
            cnt[_key] += 1
            return _orig(*a, **k)

        setattr(rec, name, wrapped)
    return cnt


def run_ransac(model, pts, vp, max_instances=15, min_fitness=0.3):
    """Open3D FPFH + RANSAC + ICP, repeated; the found instance's scene points are removed."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    t = time.perf_counter()
    step = model.step
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    src.normals = o3d.utility.Vector3dVector(model.normals)
    f_src = reg.compute_fpfh_feature(src, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * step, max_nn=100))
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(step)
    scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * step, max_nn=40))
    scene.orient_normals_towards_camera_location(np.asarray(vp if vp is not None else np.zeros(3)))
    _, inl = scene.segment_plane(0.6 * step, 3, 300)
    scene = scene.select_by_index(inl, invert=True)
    found = []
    o3d.utility.random.seed(0)
    for _ in range(max_instances):
        if len(scene.points) < 0.3 * len(model.points):
            break
        f_tgt = reg.compute_fpfh_feature(scene, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * step, max_nn=100))
        r = reg.registration_ransac_based_on_feature_matching(
            src, scene, f_src, f_tgt, True, 1.5 * step, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * step)],
            reg.RANSACConvergenceCriteria(20000, 0.999))
        icp = reg.registration_icp(src, scene, step, r.transformation, reg.TransformationEstimationPointToPlane())
        if icp.fitness < min_fitness:
            break
        T = np.asarray(icp.transformation)
        found.append(T)
        from scipy.spatial import cKDTree

        placed = model.dense @ T[:3, :3].T + T[:3, 3]
        d, _ = cKDTree(placed).query(np.asarray(scene.points), k=1)
        scene = scene.select_by_index(np.flatnonzero(d > 1.5 * step))
    return found, time.perf_counter() - t


def run_cv_ppf(model, pts, vp, k):
    """OpenCV's PPF3DDetector on the plane-free scene; the k best-voted poses (k = true count)."""
    import cv2

    t = time.perf_counter()
    m = np.c_[model.points, model.normals].astype(np.float32)
    det = cv2.ppf_match_3d_PPF3DDetector(0.05, 0.05)
    det.trainModel(m)
    o3d = _o3d()
    sc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(model.step)
    sc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * model.step, max_nn=40))
    sc.orient_normals_towards_camera_location(np.asarray(vp if vp is not None else np.zeros(3)))
    _, inl = sc.segment_plane(0.6 * model.step, 3, 300)       # the support plane, as for the others
    sc = sc.select_by_index(inl, invert=True)
    s = np.c_[np.asarray(sc.points), np.asarray(sc.normals)].astype(np.float32)
    poses = sorted(det.match(s, 1.0 / 5.0, 0.05), key=lambda p: -p.numVotes)
    # refined with the same Open3D point-to-plane ICP as the other methods
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    out = []
    for p in poses[:k]:
        r = reg.registration_icp(src, sc, 1.5 * model.step, np.asarray(p.pose, dtype=np.float64),
                                 reg.TransformationEstimationPointToPlane())
        out.append(np.asarray(r.transformation))
    return out, time.perf_counter() - t


# ---------------------------------------------------------------- scenes
def milk_cases(n, rng, base_rec=None):
    from scipy.spatial.transform import Rotation

    from cellctl.vision import recognize as rec
    from cellctl.vision.io import read_cloud

    m = read_cloud(SHARED / "pcl/milk.pcd")
    s = read_cloud(SHARED / "pcl/milk_cartoon_all_small_clorox.pcd")
    model = rec.prepare_model(m.points).warm()   # per-model work, once, not timed
    base_model = base_rec.prepare_model(m.points).warm() if base_rec is not None else None
    for i in range(n):
        T = np.eye(4)
        if i:
            T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            T[:3, 3] = rng.uniform(-1, 1, 3)
        pts = s.points @ T[:3, :3].T + T[:3, 3]
        vp = rec.estimate_viewpoint(pts, s.grid_index, s.organized_shape)
        yield "milk (real)", model, pts, vp, [T], np.ones(1), base_model


def bin_cases(name, mesh, counts, seeds, shape=(480, 640), fx=572.4, base_rec=None):
    from cellctl.vision import recognize as rec
    from cellctl.vision.recognize_synth import random_bin

    model = rec.prepare_model(mesh=mesh).warm()   # per-model work, once, not timed
    # the baseline module prepares its own model (its PPF tables may differ from ours)
    base_model = base_rec.prepare_model(mesh=mesh).warm() if base_rec is not None else None
    for n, seed in zip(counts, seeds):
        sc = random_bin(mesh, n, seed=seed, spread=0.65, noise=0.0008, shape=shape, fx=fx)
        vp = rec.estimate_viewpoint(sc.points, sc.grid_index, sc.shape)
        yield f"{name} bin", model, sc.points, vp, sc.poses, sc.visible, base_model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer scenes")
    ap.add_argument("--methods", default="ours,ransac,cv-ppf", help="comma list: ours, ours+fpfh, ransac, cv-ppf")
    ap.add_argument("--sets", default="milk,cad,duck,driller,bunny", help="comma list of scene sets")
    ap.add_argument("--out", default=None, help="write the markdown table here too")
    ap.add_argument("--baseline", default=None, metavar="FILE",
                    help="a previous revision of cellctl/vision/recognize.py (e.g. from `git show REV:...`), "
                         "run as method 'base' on the same scenes in this process, with a model it prepares itself")
    ap.add_argument("--baseline-ppf", default=None, metavar="FILE",
                    help="the same revision's cellctl/vision/recognize_ppf.py, for the --baseline module to use "
                         "(without it the baseline votes with the working tree's recognize_ppf)")
    ap.add_argument("--workers", type=int, default=2, help="recognize's worker threads (default 2)")
    ap.add_argument("--o3d-threads", type=int, default=2, help="Open3D's threads (default 2)")
    ap.add_argument("--critical-path", action="store_true",
                    help="also estimate each 'ours'/'base' scene's critical path on --workers threads (an extra "
                         "untimed run per scene, see critical_path) and print its median")
    ap.add_argument("--count-work", action="store_true",
                    help="count each 'ours'/'base' scene's ICP calls, verifications and vote rounds (printed per scene, "
                         "summed per set): a load-independent measure of the work")
    ap.add_argument("--heldout", action="store_true",
                    help="held-out scenes (not used for tuning): bins of 4/7/10/12 parts from seeds 1000-1033, "
                         "milk under other random transforms")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    base_rec = None
    if args.baseline:
        import importlib.util

        import cellctl.vision as vision_pkg
        import cellctl.vision.recognize_ppf as current_ppf

        if args.baseline_ppf:
            # the baseline's `from cellctl.vision import recognize_ppf` binds the old vote
            pspec = importlib.util.spec_from_file_location("recognize_ppf_baseline", args.baseline_ppf)
            base_ppf = importlib.util.module_from_spec(pspec)
            sys.modules["recognize_ppf_baseline"] = base_ppf
            pspec.loader.exec_module(base_ppf)
            sys.modules["cellctl.vision.recognize_ppf"] = base_ppf
            vision_pkg.recognize_ppf = base_ppf
        try:
            spec = importlib.util.spec_from_file_location("recognize_baseline", args.baseline)
            base_rec = importlib.util.module_from_spec(spec)
            sys.modules["recognize_baseline"] = base_rec
            spec.loader.exec_module(base_rec)
        finally:
            sys.modules["cellctl.vision.recognize_ppf"] = current_ppf
            vision_pkg.recognize_ppf = current_ppf
        if args.baseline_ppf and getattr(base_rec, "ppf", None) is current_ppf:
            raise SystemExit("--baseline-ppf: the baseline module did not take the given recognize_ppf")
    o3d = _o3d()
    o3d.utility.set_max_threads(max(1, args.o3d_threads))
    from cellctl.vision.io import read_mesh
    from cellctl.vision.recognize_synth import cad_part

    rng = np.random.default_rng(1 if args.heldout else 0)
    methods = args.methods.split(",")
    nmilk = 3 if args.quick else 6
    nb = 2 if args.quick else 4
    counts = ([4, 7, 10, 12] if args.heldout else [3, 6, 9, 12])[:nb]
    # seeds per family: the default set, or the held-out one (cad 1000-, duck 1010-, driller 1020-, bunny 1030-)
    seed0 = {"cad": 1000, "duck": 1010, "driller": 1020, "bunny": 1030} if args.heldout else \
        {"cad": 100, "duck": 209, "driller": 208, "bunny": 300}
    bb = base_rec if "base" in methods else None
    sets = [("milk (real)", lambda: milk_cases(nmilk, rng, base_rec=bb)),
            ("cad part", lambda: bin_cases("cad part", cad_part(), counts, range(seed0["cad"], seed0["cad"] + nb),
                                           base_rec=bb))]
    lmo = SHARED / "bop-lmo-sample/models_eval"
    for oid, nm, fam in ((9, "lmo duck", "duck"), (8, "lmo driller", "driller")):
        if (lmo / f"obj_{oid:06d}.ply").exists():
            sets.append((nm, lambda oid=oid, nm=nm, fam=fam: bin_cases(
                nm, read_mesh(lmo / f"obj_{oid:06d}.ply", "mm"), counts, range(seed0[fam], seed0[fam] + nb),
                base_rec=bb)))
    bunny = SHARED / "stanford-bunny/bun_zipper_res2.ply"
    if bunny.exists():
        sets.append(("bunny", lambda: bin_cases("bunny", read_mesh(bunny, "m"), counts,
                                                range(seed0["bunny"], seed0["bunny"] + nb), base_rec=bb)))
    wanted = args.sets.split(",")
    sets = [(n, g) for n, g in sets if any(w in n for w in wanted)]
    rows, crit_rows, work_rows = [], [], []
    n_same = [0, 0]    # scenes where ours and base return the same poses (to 9 decimals), scenes run by both
    counters = {}
    if args.count_work:
        from cellctl.vision import recognize as ours_rec

        counters["ours"] = count_work(ours_rec)
        if base_rec is not None:
            counters["base"] = count_work(base_rec)
    for set_name, gen in sets:
        agg = {m: {"tp_s": 0, "tp_l": 0, "want": 0, "found": 0, "correct": 0, "t": [], "cpu": [], "rot": [],
                   "dist": [], "crit": [],
                   "work": dict.fromkeys(("icp", "verify", "votes", "icp_run", "verify_run"), 0)} for m in methods}
        for case_name, model, pts, vp, truth, vis, base_model in gen():
            poses = {}
            for m in methods:
                cnt = counters.get(m)
                if cnt is not None:
                    cnt.update(dict.fromkeys(cnt, 0))
                c0 = time.process_time()
                if m == "ours":
                    found, dt = run_ours(model, pts, vp, workers=args.workers)
                elif m == "base":
                    if base_rec is None:
                        raise SystemExit("method 'base' needs --baseline FILE")
                    found, dt = run_ours(base_model, pts, vp, rec=base_rec, workers=args.workers)
                elif m == "ours+fpfh":
                    found, dt = run_ours(model, pts, vp, methods=("ppf", "fpfh"))
                elif m == "ransac":
                    found, dt = run_ransac(model, pts, vp)
                elif m == "cv-ppf":
                    found, dt = run_cv_ppf(model, pts, vp, len(truth))
                else:
                    raise SystemExit(f"unknown method {m}")
                cpu = time.process_time() - c0
                if m in ("ours", "base"):
                    poses[m] = [np.round(T, 9).tolist() for T in found]
                r = match(found, truth, model.centre, model.diameter, vis)
                a = agg[m]
                work = ""
                if cnt is not None:
                    for k in a["work"]:
                        a["work"][k] += cnt[k]
                    work = (f" icp {cnt['icp']} verify {cnt['verify']} votes {cnt['votes']}"
                            f" (computed: icp {cnt['icp_run']} verify {cnt['verify_run']})")
                crit = ""
                if args.critical_path and m in ("ours", "base"):
                    a["crit"].append(critical_path(base_model if m == "base" else model, pts, vp,
                                                       rec=base_rec if m == "base" else None,
                                                   workers=args.workers)[1])
                    crit = f" critical path {a['crit'][-1] * 1000:.0f} ms"
                a["cpu"].append(cpu)
                a["tp_s"] += r["tp_strict"]
                a["tp_l"] += r["tp_loose"]
                a["want"] += r["n_want"]
                a["found"] += r["n_found"]
                a["correct"] += r["correct_found"]
                a["t"].append(dt)
                a["rot"] += r["rot"]
                a["dist"] += r["dist"]
                print(f"{case_name:14s} {m:9s} n={len(truth):2d} found={r['n_found']:2d} "
                      f"strict={r['tp_strict']}/{r['n_want']} loose={r['tp_loose']}/{r['n_want']} fp={r['fp']} "
                      f"{dt * 1000:.0f} ms (cpu {cpu * 1000:.0f} ms){crit}{work} load {os.getloadavg()[0]:.1f}",
                      file=sys.stderr, flush=True)
            if len(poses) == 2:
                n_same[0] += poses["ours"] == poses["base"]
                n_same[1] += 1
        for m in methods:
            a = agg[m]
            if a["crit"]:
                crit_rows.append((set_name, m, a["crit"]))
            if m in counters:
                work_rows.append((set_name, m, a["work"]))
            rows.append((set_name, m, len(a["t"]), a["want"],
                         a["tp_s"] / max(a["want"], 1), a["tp_l"] / max(a["want"], 1),
                         a["correct"] / max(a["found"], 1) if a["found"] else float("nan"),
                         float(np.median(a["rot"])) if a["rot"] else float("nan"),
                         float(np.median(a["dist"])) * 100 if a["dist"] else float("nan"),
                         float(np.median(a["t"])) * 1000, float(np.median(a["cpu"])) * 1000))
    hdr = ("| scenes | method | n scenes | instances >=50% visible | recall strict (2 deg, 1% d) | recall loose "
           "(5 deg, 5% d) | precision (loose) | median rot err (deg) | median pos err (% d) | median time (ms) | "
           "median CPU (ms) |")
    lines = [hdr, "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.1%} | {r[5]:.1%} | {r[6]:.1%} | {r[7]:.2f} | "
                     f"{r[8]:.2f} | {r[9]:.0f} | {r[10]:.0f} |")
    for m in methods:
        if m != "ours" and "ours" in methods:
            t_o = [r[9] for r in rows if r[1] == "ours"]
            t_m = [r[9] for r in rows if r[1] == m]
            c_o = [r[10] for r in rows if r[1] == "ours"]
            c_m = [r[10] for r in rows if r[1] == m]
            lines.append(f"\nmedian time ours / {m} per set: "
                         + ", ".join(f"{a / b:.2f}" for a, b in zip(t_o, t_m))
                         + "; median CPU ours / " + m + ": " + ", ".join(f"{a / b:.2f}" for a, b in zip(c_o, c_m)))
    if n_same[1]:
        lines.append(f"\nours and base: {n_same[1] - n_same[0]} of {n_same[1]} scenes differ (poses to 9 decimals)")
    if args.critical_path:
        lines.append("\nmedian critical-path estimate (ms) on " + str(args.workers) + " threads: " + "; ".join(
            f"{set_name} {m} {float(np.median(c)) * 1000:.0f}" for set_name, m, c in crit_rows))
    if work_rows:
        lines.append("\nwork per set (ICP calls / verifications / vote rounds, summed over its scenes; in brackets the "
                     "ICP calls / verifications computed, not taken from the call's memo): " + "; ".join(
            f"{set_name} {m} {w['icp']} / {w['verify']} / {w['votes']} ({w['icp_run']} / {w['verify_run']})"
            for set_name, m, w in work_rows))
    la = os.getloadavg()
    lines.append(f"\nload average at the end: {la[0]:.1f} {la[1]:.1f} {la[2]:.1f} (2 cores shared)")
    table = "\n".join(lines)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
