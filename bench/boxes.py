"""Benchmark: box detection on synthetic pallets, cellctl.vision.boxes vs. a naive baseline.

Usage: .venv/bin/python bench/boxes.py [--scenes N] [--sxga M] [--seed S]

Scenes come from bench/synth_pallet.py (exact ray casting, ToF-like noise). Both methods get the
same depth image, intrinsics, T_base_camera and requested size. The project side is what
`cellctl detect-boxes` runs: detect_boxes, then the support / height check (boxsupport). A
detection is correct when its centre is within half the smallest face dimension of a
ground-truth box of the requested size; recall counts required boxes (looked-at face >= 60 %
visible); boxes of another size must not be reported. Yaw is compared modulo 180 deg (90 deg for square footprints).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import open3d as o3d  # noqa: E402

import synth_pallet as sp  # noqa: E402
from cellctl.frame import depth_to_points  # noqa: E402
from cellctl.vision.boxes import BoxDetection, detect_boxes  # noqa: E402
from cellctl.vision.boxsupport import verify_support  # noqa: E402


def project_detect(depth, intr, box_size, *, T_base_camera):
    """What `cellctl detect-boxes` runs: the detector, then the support / height check."""
    dets = detect_boxes(depth, intr, box_size, T_base_camera=T_base_camera)
    return verify_support(dets, depth, intr, T_base_camera=T_base_camera, box_size=box_size).kept


def baseline_detect(depth, intr, box_size, *, T_base_camera):
    """Naive baseline: floor RANSAC, DBSCAN clusters, oriented bounding box per cluster."""
    L, W, H = box_size
    P = depth_to_points(depth, intr).astype(np.float64)
    P = P @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)).voxel_down_sample(0.01)
    if len(pcd.points) < 50:
        return []
    _, inl = pcd.segment_plane(0.015, 3, 200)
    rest = pcd.select_by_index(inl, invert=True)
    if len(rest.points) < 20:
        return []
    lab = np.asarray(rest.cluster_dbscan(0.02, 15))
    Q = np.asarray(rest.points)
    out = []
    for k in range(lab.max() + 1 if lab.size else 0):
        C = Q[lab == k]
        if len(C) < 30:
            continue
        obb = o3d.geometry.OrientedBoundingBox.create_from_points(o3d.utility.Vector3dVector(C))
        ext = np.asarray(obb.extent)
        R = np.asarray(obb.R)
        # axes: the one closest to base z is the height; the longer remaining one the length
        iz = int(np.argmax(np.abs(R[2, :])))
        rest_ax = [i for i in range(3) if i != iz]
        il, iw = sorted(rest_ax, key=lambda i: -ext[i])
        dims = np.array([ext[il], ext[iw]])
        if np.any(np.abs(dims - [L, W]) > 0.2 * np.array([L, W])):
            continue
        z = R[:, iz] * np.sign(R[2, iz])
        x = R[:, il]
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
        top = np.asarray(obb.center) + z * ext[iz] / 2
        T[:3, 3] = top - z * H / 2
        out.append(BoxDetection(T=T, size=np.array(box_size), score=0.5))
    return out


MATCH_DEG = 10.0     # a detection matches a box only when its yaw and tilt are this close


def _angles(g, d, square):
    """(yaw, tilt) error in degrees of detection pose ``d`` against box pose ``g``; yaw about the
    detection's z, modulo the footprint's symmetry (180 deg, or 90 for a square footprint)."""
    zg, zd = g[:3, 2], d[:3, 2]
    tilt = math.degrees(math.acos(float(np.clip(zg @ zd, -1, 1))))
    xg = g[:3, 0] - (g[:3, 0] @ zd) * zd
    xg /= np.linalg.norm(xg)
    xd = d[:3, 0]
    a = math.degrees(math.atan2(float(np.cross(xg, xd) @ zd), float(xg @ xd)))
    period = 90.0 if square else 180.0
    return abs((a + period / 2) % period - period / 2), tilt


def evaluate(dets, scene):
    """Match detections to ground truth -> dict of counts and error lists. A detection matches a
    box when its centre is within half the box's smallest seen side and its yaw and tilt are
    within MATCH_DEG (a box found turned 90 deg is a false box and a miss)."""
    L, W, H = scene.box_size
    thr = 0.5 * (min(W, H) if scene.view == "front" else min(L, W))
    square = abs(L - W) < 1e-9
    gts = scene.boxes
    pairs = []
    for i, d in enumerate(dets):
        for j, g in enumerate(gts):
            e = float(np.linalg.norm(d.T[:3, 3] - g.T[:3, 3]))
            if e < thr:
                yaw, tilt = _angles(g.T, d.T, square)
                if yaw <= MATCH_DEG and tilt <= MATCH_DEG:
                    pairs.append((e, i, j, yaw, tilt))
    pairs.sort()
    used_d, used_g = set(), set()
    r = {"tp": 0, "fp": 0, "req": 0, "found": 0, "centre": [], "yaw": [], "tilt": []}
    for e, i, j, yaw, tilt in pairs:
        if i in used_d or j in used_g:
            continue
        used_d.add(i)
        used_g.add(j)
        g = gts[j]
        if not g.requested:
            r["fp"] += 1
            continue
        r["tp"] += 1
        if g.visible >= 0.6:
            r["found"] += 1
        r["centre"].append(e)
        r["tilt"].append(tilt)
        r["yaw"].append(yaw)
    r["fp"] += len(dets) - len(used_d)
    r["req"] = sum(1 for g in gts if g.requested and g.visible >= 0.6)
    return r


def pc(a, q):
    """Percentile ``q`` of ``a``; NaN when empty."""
    return float(np.percentile(a, q)) if len(a) else float("nan")


def pooled(rs):
    """``evaluate`` results of several scenes pooled: tp, fp, req, found, precision, recall and
    the error arrays (centre in mm, yaw and tilt in degrees)."""
    tp = sum(r["tp"] for r in rs)
    fp = sum(r["fp"] for r in rs)
    req = sum(r["req"] for r in rs)
    found = sum(r["found"] for r in rs)
    return {"tp": tp, "fp": fp, "req": req, "found": found,
            "precision": tp / max(1, tp + fp), "recall": found / max(1, req),
            "centre_mm": np.array([e for r in rs for e in r["centre"]]) * 1e3,
            "yaw": np.array([e for r in rs for e in r["yaw"]]),
            "tilt": np.array([e for r in rs for e in r["tilt"]])}


def scene_plan(n_vga, n_sxga):
    kinds = ["stack", "touching", "interlock", "partial", "stray", "wrong", "empty"]
    plan = []
    for i in range(n_vga):
        plan.append((kinds[i % len(kinds)], "front" if i % 5 == 4 else "top", "vga"))
    for i in range(n_sxga):
        plan.append((kinds[i % len(kinds)], "top", "sxga"))
    return plan


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=35, help="640x480 scenes")
    ap.add_argument("--sxga", type=int, default=7, help="1280x1024 scenes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rng = np.random.default_rng(args.seed)
    res = {"project": [], "baseline": []}
    times = {"project": {"vga": [], "sxga": []}, "baseline": {"vga": [], "sxga": []}}
    cpu = {"project": {"vga": [], "sxga": []}, "baseline": {"vga": [], "sxga": []}}
    empty_fp = {"project": 0, "baseline": 0}
    cpu_seq = []
    plan = scene_plan(args.scenes, args.sxga)
    load0 = os.getloadavg()
    # warm-up (imports, first-call costs) outside the timings
    warm = sp.make_scene(np.random.default_rng(999), kind="stack")
    project_detect(warm.depth, warm.intr, warm.box_size, T_base_camera=warm.T_base_camera)
    for k, (kind, view, cam) in enumerate(plan):
        sc = sp.make_scene(rng, kind=kind, view=view, camera=cam)
        for name, fn in (("project", project_detect), ("baseline", baseline_detect)):
            t0, c0 = time.perf_counter(), time.process_time()
            dets = fn(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
            times[name][cam].append((time.perf_counter() - t0) * 1e3)
            cpu[name][cam].append((time.process_time() - c0) * 1e3)
            if name == "project":
                cpu_seq.append(cpu[name][cam][-1])
            r = evaluate(dets, sc)
            res[name].append(r)
            if kind == "empty":
                empty_fp[name] += len(dets)
        rp = res["project"][-1]
        print(f"[{k + 1:2d}/{len(plan)}] {kind:9s} {view:5s} {cam:4s} size {sc.box_size}: required {rp['req']:2d} "
              f"found {rp['found']:2d} fp {rp['fp']}  baseline found {res['baseline'][-1]['found']:2d} "
              f"fp {res['baseline'][-1]['fp']}", file=sys.stderr)

    def summary(name):
        m = pooled(res[name])
        ce, yaw, tilt = m["centre_mm"], m["yaw"], m["tilt"]
        return {"precision": m["precision"], "recall": m["recall"], "ce50": pc(ce, 50),
                "ce95": pc(ce, 95), "yaw95": pc(yaw, 95), "tilt95": pc(tilt, 95),
                "t50": pc(times[name]["vga"], 50), "t95": pc(times[name]["vga"], 95),
                "c50": pc(cpu[name]["vga"], 50), "t50x": pc(times[name]["sxga"], 50),
                "c50x": pc(cpu[name]["sxga"], 50),
                "empty_fp": empty_fp[name], "req": m["req"], "dets": m["tp"] + m["fp"]}

    s = {n: summary(n) for n in res}
    rows = [("precision", "precision", "{:.1%}"), ("recall (>= 60 % visible)", "recall", "{:.1%}"),
            ("centre error p50 (mm)", "ce50", "{:.1f}"), ("centre error p95 (mm)", "ce95", "{:.1f}"),
            ("yaw error p95 (deg)", "yaw95", "{:.2f}"), ("tilt error p95 (deg)", "tilt95", "{:.2f}"),
            ("time p50 640x480 (ms, wall)", "t50", "{:.0f}"), ("time p95 640x480 (ms, wall)", "t95", "{:.0f}"),
            ("CPU time p50 640x480 (ms)", "c50", "{:.0f}"), ("time p50 1280x1024 (ms, wall)", "t50x", "{:.0f}"),
            ("CPU time p50 1280x1024 (ms)", "c50x", "{:.0f}"),
            ("boxes on empty pallets", "empty_fp", "{:d}")]
    load1 = os.getloadavg()
    print(f"scenes: {len(plan)} ({args.scenes} x 640x480, {args.sxga} x 1280x1024), required boxes: "
          f"{s['project']['req']}, seed {args.seed}; load average (1/5/15 min) at start "
          f"{load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f}, at end {load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} "
          f"on {os.cpu_count()} cores")
    print("| metric | project | baseline | project / baseline |")
    print("|---|---|---|---|")
    for label, key, fmt in rows:
        a, b = s["project"][key], s["baseline"][key]
        ratio = (a / b) if isinstance(a, float) and b not in (0, 0.0) and not math.isnan(b) else float("nan")
        print(f"| {label} | {fmt.format(a)} | {fmt.format(b)} | {ratio:.2f} |")
    # the project by view
    print()
    print("| project, by view | scenes | required | precision | recall | centre p95 (mm) | yaw p95 (deg) | tilt p95 (deg) | CPU p50 640x480 (ms) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for view in ("top", "front"):
        rs = [r for r, (k, v, c) in zip(res["project"], plan) if v == view]
        cv = [t for t, (k, v, c) in zip(cpu_seq, plan) if v == view and c == "vga"]
        if not rs:
            continue
        m = pooled(rs)
        print(f"| {view} | {len(rs)} | {m['req']} | {m['precision']:.1%} | {m['recall']:.1%} | "
              f"{pc(m['centre_mm'], 95):.1f} | {pc(m['yaw'], 95):.2f} | {pc(m['tilt'], 95):.2f} | "
              f"{float(np.median(cv)) if cv else float('nan'):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
