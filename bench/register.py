"""Benchmark: cellctl's locate pipeline vs Open3D's global-registration tutorial pipeline, same inputs.

Baseline (the pipeline a user would otherwise take): voxel = model diameter / 30, normals radius
2 voxels, FPFH radius 5 voxels, RANSAC 100000 iterations / 0.999 with mutual filter and the
tutorial's edge-length (0.9) and distance (1.5 voxels) checkers, then point-to-plane ICP at 0.4
voxel on the full clouds.

Cases: (a) real scans with ground truth — Stanford bun045/bun090/bun315 -> bun000, PCL bun4 -> bun0,
PCL milk.pcd in its cluttered scene after random rigid transforms of the scene; (b) synthetic CAD
to scan — meshes (Stanford bunny, L-bracket, flange with holes, pin shaft with head, BOP LM-O
models) ray-cast as single-view scans with 30-70 % of the surface visible, clutter, a table,
noise sigma 0.5 / 1 / 2 mm and 1 % outliers. Success: rotation < 2 deg and translation < 1 % of
the model diameter (the pin shaft, a body of revolution, is scored on its axis and top-face
centre; the 4-hole flange up to 90 deg about its axis; strict rates are printed too).
Prints per-case rows, a summary with p50/p95 errors, success rates and the time ratio.

Run: .venv/bin/python bench/register.py [--trials N] [--parts a,b] [--sigmas 0.5,1,2] [--no-real]
     .venv/bin/python bench/register.py --absent 0:10   (parts absent from the scene: false detections)
Data from ../shared/data (skipped with a message when absent).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO))

BUN_GT = {
    "bun045": [[0.826350588, -0.010600376, 0.563056248, -0.052021100], [0.004136681, 0.999910111, 0.012753743, -0.000383981],
               [-0.563140830, -0.008209879, 0.826320158, -0.010922300], [0, 0, 0, 1]],
    "bun090": [[-0.003101617, 0.000374929, 0.999995120, 0.000022076], [-0.001326438, 0.999999048, -0.000379044, -0.000033461],
               [-0.999994310, -0.001327608, -0.003101117, -0.000072088], [0, 0, 0, 1]],
    "bun315": [[0.704559271, -0.014578006, -0.709495395, -0.006460170], [0.021481809, 0.999768927, 0.000790097, -0.000013612],
               [0.709319931, -0.015797915, 0.704709629, -0.012906400], [0, 0, 0, 1]],
}


def tutorial_pipeline(model_pts, scene_pts, seed=0):
    """Open3D global registration tutorial, default parameters (see module docstring)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    from cellctl.vision.preprocess import diameter

    def prep(p, v):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, dtype=np.float64)))
        down = pcd.voxel_down_sample(v)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        f = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
        return pcd, down, f

    v = diameter(model_pts) / 30.0
    src, src_d, src_f = prep(model_pts, v)
    dst, dst_d, dst_f = prep(scene_pts, v)
    o3d.utility.random.seed(seed)
    r = reg.registration_ransac_based_on_feature_matching(
        src_d, dst_d, src_f, dst_f, True, 1.5 * v, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    for c in (src, dst):
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
    icp = reg.registration_icp(src, dst, 0.4 * v, r.transformation, reg.TransformationEstimationPointToPlane())
    return np.asarray(icp.transformation)


def ours(model_path_or_tpl, scene_pts, lib, seed=0):
    """cellctl's locate as the CLI and the task run it (template + features from the model library)."""
    from cellctl.tasks.locate import locate_in_points
    from cellctl.vision.register import LocateOptions, locate

    if isinstance(model_path_or_tpl, (str, Path)):
        res, _ = locate_in_points(scene_pts, str(model_path_or_tpl), seed=seed, cache_dir=lib.cache_dir)
        return res
    return locate(model_path_or_tpl, scene_pts, options=LocateOptions(seed=seed))


def warmup(lib, tmp):
    """Both pipelines, untimed, on a scene outside the benchmark's sets (a view of the gear, which
    is no benchmark part, so no benchmark model's library entry or in-memory table is made here),
    once with the mesh model and once with a scan used as model: the process's one-time costs
    (imports inside the pipelines, thread pools, first-use allocations) would otherwise fall on
    whichever pipeline runs the first timed case, which is ours."""
    import open3d as o3d

    from cellctl.vision import models as Mo

    mesh = Mo.gear()
    mesh.compute_vertex_normals()
    path = tmp / "warmup_gear.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    sc = Mo.synthetic_scene(mesh, seed=987654, noise_sigma=0.001, outlier_fraction=0.01)
    scan = Mo.synthetic_scene(mesh, seed=987655, noise_sigma=0.001, outlier_fraction=0.0, clutter=0, table=False)
    for model in (path, scan.points):
        try:
            ours(model, sc.points, lib)
        except ValueError:
            pass
        tutorial_pipeline(np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices) if model is path else model,
                          sc.points)


def plate_part():
    """A 100 x 70 x 6 mm plate with a rib along one edge and a boss (metres)."""
    from cellctl.vision import models as Mo

    b = Mo._box
    return Mo._merge([b(0.10, 0.07, 0.006, (0, 0, 0)), b(0.10, 0.008, 0.02, (0, 0, 0.006)),
                      b(0.02, 0.02, 0.012, (0.07, 0.04, 0.006))])


def housing_part():
    """An open box shell 90 x 70 x 50 mm, 5 mm walls, a boss on one wall (metres)."""
    from cellctl.vision import models as Mo

    b, t = Mo._box, 0.005
    return Mo._merge([b(0.09, 0.07, t, (0, 0, 0)), b(t, 0.07, 0.05, (0, 0, 0)), b(t, 0.07, 0.05, (0.085, 0, 0)),
                      b(0.09, t, 0.05, (0, 0, 0)), b(0.09, t, 0.05, (0, 0.065, 0)),
                      b(0.02, 0.012, 0.02, (0.035, -0.012, 0.015))])


def absent_scene(part_mesh, seed, *, kind="fit"):
    """A camera view (points in the camera frame, metres) of a table and four clutter objects and
    no part: kind "fit" makes the first one a box of about the part's bounding box (0.95-1.25 x
    each side, sides permuted), so the part's faces can lie flush on its faces and corners;
    "clutter" makes all four random boxes / a cylinder of 0.3-1.2 part diameters. Noise sigma
    0.5 / 1 / 2 mm by seed, 1 % outliers."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from cellctl.frame import Intrinsics
    from cellctl.vision import models as Mo

    intr = Intrinsics(640, 480, 570.0, 570.0, 319.5, 239.5)
    rng = np.random.default_rng(seed)
    ext = np.asarray(part_mesh.get_axis_aligned_bounding_box().get_extent())
    D = float(np.linalg.norm(ext))
    items = [(Mo._box(8 * D + 1.0, 8 * D + 1.0, 0.02, (-(4 * D + 0.5), -(4 * D + 0.5), -0.02)), np.eye(4))]
    for k in range(4):
        if kind == "fit" and k == 0:
            e = np.maximum(np.sort(ext)[::-1][rng.permutation(3)] * rng.uniform(0.95, 1.25, 3), 0.02)
            c = o3d.geometry.TriangleMesh.create_box(*e)
            c.translate((-e[0] / 2, -e[1] / 2, 0))
            r = 0.0 if rng.uniform() < 0.5 else D * rng.uniform(0.2, 0.6)
        else:
            s = D * rng.uniform(0.3, 1.2)
            if k % 3 == 2:
                c = o3d.geometry.TriangleMesh.create_cylinder(s / 3, s, resolution=32)
                c.translate((0, 0, s / 2))
            else:
                e = (s, s * rng.uniform(0.5, 1), s * rng.uniform(0.4, 1))
                c = o3d.geometry.TriangleMesh.create_box(*e)
                c.translate((-e[0] / 2, -e[1] / 2, 0))
            r = D * rng.uniform(0.7, 1.4)
        a = rng.uniform(0, 2 * np.pi)
        Tc = np.eye(4)
        Tc[:3, :3] = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix()
        Tc[:3, 3] = [r * np.cos(a), r * np.sin(a), 0]
        items.append((c, Tc))
    elev, az = rng.uniform(np.radians(25), np.radians(80)), rng.uniform(0, 2 * np.pi)
    dist = max(0.4, 3.0 * D) * rng.uniform(0.9, 1.3)
    centre = np.array([0, 0, 0.03])
    eye = centre + dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    T_wc = Mo._look_at(eye, centre + rng.normal(0, 0.1 * D, 3))
    sigma = (0.0005, 0.001, 0.002)[seed % 3]
    pts, _ = Mo.render_scan(items, np.linalg.inv(T_wc), intr, noise_sigma=sigma, outlier_fraction=0.01, seed=seed)
    return pts


def run_absent(lib, tmp, seeds, min_confidence=0.35, min_fitness=0.1) -> int:
    """Parts sought in scenes without them (``absent_scene``, both kinds): every pose reported
    with confidence >= ``min_confidence`` and fitness >= ``min_fitness`` (what `cellctl locate`
    would print) is a false detection. Prints per case and per part; returns the count."""
    import open3d as o3d

    from cellctl.vision import models as Mo

    parts = {"bracket": Mo.l_bracket(), "plate": plate_part(), "housing": housing_part(), "flange": Mo.flange()}
    total = n = 0
    for name, mesh in parts.items():
        mesh.compute_vertex_normals()
        path = tmp / f"absent_{name}.ply"
        o3d.io.write_triangle_mesh(str(path), mesh)
        found = 0
        for kind in ("fit", "clutter"):
            for s in seeds:
                try:
                    r = ours(path, absent_scene(mesh, s, kind=kind), lib)
                    q = r.quality
                    credible = q["confidence"] >= min_confidence and q["fitness"] >= min_fitness
                    line = (f"confidence {q['confidence']:.3f} fitness {q['fitness']:.3f} free space "
                            f"{q.get('free_space_violation', 0.0):.3f} boundary {q.get('boundary_continuation', 0.0):.3f}")
                except ValueError as e:
                    credible, line = False, f"no pose ({e})"
                found += credible
                n += 1
                print(f"absent {name:8s} {kind:7s} seed {s:4d} {'FALSE DETECTION' if credible else 'refused        '} {line}",
                      flush=True)
        print(f"absent {name}: {found} of {2 * len(seeds)} scenes give a credible pose")
        total += found
    print(f"\nabsent parts: {total} of {n} scenes give a credible pose (exit 0 of `cellctl locate`)")
    return total


def scores(T, G, D, sym=None):
    """(rotation deg, translation m, success, strict success). ``sym``: None, ("axis", (axis, point))
    for a body of revolution, or ("discrete", [S, ...]) model-frame symmetry transforms; the errors
    are then taken up to the symmetry, strict success ignores it."""
    from cellctl.vision.metrics import pose_error, symmetric_pose_error

    a0, d0 = pose_error(T, G)
    strict = bool(a0 < 2.0 and d0 < 0.01 * D)
    if sym is None:
        return a0, d0, strict, strict
    if sym[0] == "axis":
        ang, dist = symmetric_pose_error(T, G, continuous_axis=sym[1])
    else:
        ang, dist = symmetric_pose_error(T, G, symmetries=sym[1])
    return ang, dist, bool(ang < 2.0 and dist < 0.01 * D), strict


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main(argv=None) -> int:
    import open3d as o3d

    from cellctl.vision import io
    from cellctl.vision import models as Mo
    from cellctl.vision.preprocess import diameter

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="synthetic trials per part and noise level")
    ap.add_argument("--parts", default="bunny,bracket,flange,pin,lmo_ape,lmo_driller")
    ap.add_argument("--sigmas", default="0.5,1,2", help="noise sigma list, mm")
    ap.add_argument("--milk", type=int, default=3, help="random transforms of the milk scene")
    ap.add_argument("--trial-offset", type=int, default=0,
                    help="first trial index: synthetic trial t uses seed 1000 x (10 x sigma in mm) + t and milk "
                         "transform s uses random state 100 + s, so an offset of 4 with --trials 4 gives a "
                         "held-out set disjoint from the default one")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-warmup", action="store_true",
                    help="skip the untimed warm-up (both pipelines once on a scene outside the benchmark's sets "
                         "before the first timed case, so neither pays the process's one-time start-up costs)")
    ap.add_argument("--absent", default=None, metavar="A:B",
                    help="instead of the benchmark: parts (L-bracket, plate, housing, flange) sought in scenes "
                         "without them, seeds A..B-1 of each scene kind (a box of about the part's size among "
                         "clutter, or clutter only); counts the credible false poses (audit R2)")
    ap.add_argument("--detail", action="store_true",
                    help="per case: our stage times and, for a failure, whether a correct pose was among "
                         "the scored hypotheses (ranked wrong) or not (never hypothesised)")
    a = ap.parse_args(argv)
    o3d.utility.set_max_threads(a.threads)
    tmp = Path(tempfile.mkdtemp(prefix="cellctl-bench-"))
    lib = Mo.ModelLibrary(tmp / "cache")
    rows = []
    if a.absent:
        lo, hi = (int(x) for x in a.absent.split(":"))
        run_absent(lib, tmp, range(lo, hi))
        return 0
    if not a.no_warmup:
        warmup(lib, tmp)

    def run_case(group, name, model, scene_pts, G, D, sym=None, model_path=None, sigma=None):
        t0 = time.perf_counter()
        c0 = time.process_time()
        m0 = time.thread_time()
        r = None
        try:
            r = ours(model_path if model_path is not None else model, scene_pts, lib)
            T1 = r.T_scene_model
        except ValueError:
            T1 = np.eye(4)
        t1 = time.perf_counter() - t0
        cpu1 = time.process_time() - c0
        main1 = time.thread_time() - m0
        t0 = time.perf_counter()
        c0 = time.process_time()
        T2 = tutorial_pipeline(model if not hasattr(model, "points") else np.asarray(model.points), scene_pts)
        t2 = time.perf_counter() - t0
        cpu2 = time.process_time() - c0
        a1, d1, ok1, st1 = scores(T1, G, D, sym)
        a2, d2, ok2, st2 = scores(T2, G, D, sym)
        rows.append(dict(group=group, name=name, sigma=sigma, ours=(a1, d1, ok1, t1, st1), base=(a2, d2, ok2, t2, st2),
                         cpu=cpu1, cpu_base=cpu2, cpu_main=main1))
        print(f"{group:5s} {name:28s} ours {'OK ' if ok1 else 'BAD'} {a1:7.3f} deg {d1 * 1000:8.3f} mm {t1:6.2f} s"
              f" | tutorial {'OK ' if ok2 else 'BAD'} {a2:7.3f} deg {d2 * 1000:8.3f} mm {t2:6.2f} s", flush=True)
        if a.detail and r is not None:
            tm = " ".join(f"{k} {v:.2f}" for k, v in r.timings.items() if k != "total")
            line = f"      stages: {tm} | cpu {cpu1:.2f} s (main thread {main1:.2f} s; tutorial {cpu2:.2f} s) | retried {r.info.get('retried')} | {r.info.get('coarse_method')}"
            if not ok1:
                errs = [scores(alt["T"], G, D, sym) for alt in r.alternatives]
                hit = [k for k, e in enumerate(errs) if e[2]]
                line += (f" | FAIL: correct pose ranked #{hit[0]} of {len(errs)} (score {r.alternatives[hit[0]]['fitness']:.3f}"
                         f" vs best {r.alternatives[0]['fitness']:.3f})" if hit else
                         f" | FAIL: no correct pose among the {len(errs)} best hypotheses"
                         f" (best {errs[0][0]:.1f} deg {errs[0][1] * 1000:.1f} mm, score {r.alternatives[0]['fitness']:.3f})")
                if errs and errs[0][2]:
                    line += " (fine stage lost it)"
            print(line, flush=True)

    if not a.no_real:
        sb, sp = SHARED / "stanford-bunny", SHARED / "pcl"
        if (sb / "bun000.ply").exists():
            b0 = io.read_cloud(sb / "bun000.ply").points
            for k, G in BUN_GT.items():
                m = io.read_cloud(sb / f"{k}.ply").points
                run_case("real", f"{k}->bun000", m, b0, np.array(G), diameter(m))
        else:
            print(f"skip: {sb} absent")
        if (sp / "bun0.pcd").exists():
            m = io.read_cloud(sp / "bun4.pcd").points
            run_case("real", "pcl bun4->bun0", m, io.read_cloud(sp / "bun0.pcd").points, np.array(BUN_GT["bun045"]),
                     diameter(m))
            milk = io.read_cloud(sp / "milk.pcd").points
            scene = io.read_cloud(sp / "milk_cartoon_all_small_clorox.pcd").points
            from scipy.spatial.transform import Rotation

            for s in range(a.trial_offset, a.trial_offset + a.milk):
                T = np.eye(4)
                T[:3, :3] = Rotation.random(random_state=100 + s).as_matrix()
                T[:3, 3] = np.random.default_rng(100 + s).uniform(-0.5, 0.5, 3)
                run_case("real", f"milk in clutter #{s}", milk, scene @ T[:3, :3].T + T[:3, 3], T, diameter(milk))
        else:
            print(f"skip: {sp} absent")

    if not a.no_synthetic:
        meshes = {"bracket": Mo.l_bracket(), "flange": Mo.flange(), "pin": Mo.pin_shaft()}
        bunny = SHARED / "stanford-bunny" / "bun_zipper_res2.ply"
        if bunny.exists():
            meshes["bunny"] = io.read_mesh(bunny)
        lmo = SHARED / "bop-lmo-sample" / "models_eval"
        for nm, f in (("lmo_ape", "obj_000001.ply"), ("lmo_driller", "obj_000008.ply"), ("lmo_can", "obj_000005.ply")):
            if (lmo / f).exists():
                meshes[nm] = io.read_mesh(lmo / f)
        for part in a.parts.split(","):
            if part not in meshes:
                print(f"skip: part {part} not available")
                continue
            mesh = meshes[part]
            path = tmp / f"{part}.ply"
            mesh.compute_vertex_normals()
            o3d.io.write_triangle_mesh(str(path), mesh)
            tpl = lib.template(path, units="m")
            sym = None
            if part == "pin":                     # body of revolution about z (the lug is small)
                sym = ("axis", ((0, 0, 1), (0, 0, 0)))
            elif part == "flange":                # 4 bolt holes: 90 deg about z (the notch is small)
                from scipy.spatial.transform import Rotation

                sym = ("discrete", [np.r_[np.c_[Rotation.from_euler("z", k * 90, degrees=True).as_matrix(),
                                                np.zeros(3)], [[0, 0, 0, 1]]] for k in (1, 2, 3)])
            for sg in (float(x) for x in a.sigmas.split(",")):
                for t in range(a.trial_offset, a.trial_offset + a.trials):
                    seed = 1000 * int(sg * 10) + t
                    sc = Mo.synthetic_scene(mesh, seed=seed, template=tpl, noise_sigma=sg / 1000.0,
                                            outlier_fraction=0.01)
                    run_case("synth", f"{part} s={sg:g}mm #{t} vis {sc.visible_fraction:.2f}", tpl.points, sc.points,
                             sc.T_camera_model, tpl.diameter, sym=sym, model_path=path, sigma=sg)

    # summary
    import os

    print(f"\nload average {' / '.join(f'{x:.1f}' for x in os.getloadavg())}")
    for label, grp in (("real", "real"), ("synthetic", "synth"), ("all", None)):
        sel = [r for r in rows if grp is None or r["group"] == grp]
        if sel:
            co, cb = pct([r["cpu"] for r in sel], 50), pct([r["cpu_base"] for r in sel], 50)
            cm = pct([r["cpu_main"] for r in sel], 50)
            print(f"CPU time (all threads) p50, {label}: ours {co:.2f} s, tutorial {cb:.2f} s, ratio {co / cb:.2f};"
                  f" ours in its calling thread p50 {cm:.2f} s (the critical path is at least that; the rest"
                  f" ran on the worker threads)")
    print("\nsuccess: rotation < 2 deg and translation < 1% of the diameter, up to the part's symmetry "
          "(pin: axis; flange: 90 deg); 'strict' ignores the symmetry")
    print("\ntime ratio = median of our times / median of the tutorial's times on the same cases; "
          "per-case = median over the cases of (our time / the tutorial's time)")
    print("\n| set | cases | ours success (strict) | tutorial success (strict) | ours rot p50/p95 deg | ours trans p50/p95 mm |"
          " tutorial rot p50/p95 | tutorial trans p50/p95 | ours time p50 s | tutorial time p50 s | time ratio |"
          " per-case ratio p50 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    groups = [("real", lambda r: r["group"] == "real"), ("synthetic", lambda r: r["group"] == "synth"),
              ("all", lambda r: True)]
    for sg in sorted({r["sigma"] for r in rows if r["sigma"] is not None}):
        groups.append((f"synthetic sigma {sg:g} mm", lambda r, sg=sg: r["sigma"] == sg))
    for label, f in groups:
        sel = [r for r in rows if f(r)]
        if not sel:
            continue
        o = np.array([r["ours"] for r in sel], dtype=float)
        b = np.array([r["base"] for r in sel], dtype=float)
        print(f"| {label} | {len(sel)} | {o[:, 2].mean() * 100:.0f}% ({o[:, 4].mean() * 100:.0f}%) |"
              f" {b[:, 2].mean() * 100:.0f}% ({b[:, 4].mean() * 100:.0f}%) |"
              f" {pct(o[:, 0], 50):.3f} / {pct(o[:, 0], 95):.3f} | {pct(o[:, 1], 50) * 1000:.3f} / {pct(o[:, 1], 95) * 1000:.3f} |"
              f" {pct(b[:, 0], 50):.3f} / {pct(b[:, 0], 95):.3f} | {pct(b[:, 1], 50) * 1000:.3f} / {pct(b[:, 1], 95) * 1000:.3f} |"
              f" {pct(o[:, 3], 50):.2f} | {pct(b[:, 3], 50):.2f} | {pct(o[:, 3], 50) / pct(b[:, 3], 50):.2f} |"
              f" {pct(o[:, 3] / b[:, 3], 50):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
