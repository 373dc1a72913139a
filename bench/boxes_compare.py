"""Old revision vs working tree of the box detector, same cached scenes, one process.

.venv/bin/python bench/boxes_compare.py --rev REV --sets 0,1,2,3,held,fresh [--vga-only] [--reps 1]
    [--only-new] [--list] [--cache DIR]

How every change to cellctl/vision/boxes.py and boxsupport.py is judged: the old revision and
the working tree run on the same generator scenes, alternating, and every scene whose detections
differ is listed with its counts; per set precision, recall, centre / yaw error p95, and CPU time.

Sets: 0..3 = bench/boxes.py plans of that seed (35 vga + 7 sxga); held = 200-239 (one top and one
front view each, kinds cycling); fresh = 500-579 (kinds cycling, top/front alternating every 7,
all vga); partial = 100-159 partial top vga; fpartial = 600-659 partial top vga (fresh);
wrongf = 400-429 wrong front; fwrongf = 700-729 wrong front (fresh); fmix = 800-869 all kinds,
both views (fresh); nmix = 900-979 all kinds, both views; kmix = 1000-1079 all kinds, both
views, and kpartial = 1100-1159 partial top vga (kept for a final check); lmix = 1300-1379 all
kinds, both views (added unseen, run once as the final check of the kmix round); mmix =
1400-1479 all kinds, both views (added unseen for the last change of that round); nmix2 =
1500-1579 all kinds, both views (added unseen in round 11, built as kmix); gwrongf = 1600-1659
wrong front (fresh, added unseen to check round 11's row-pitch test); pmix = 1700-1779 all
kinds, both views, and hwrongf = 1800-1859 wrong front (added unseen in round 12, built as kmix
and gwrongf, for the final check of the top-depth test at coarse sampling); rmix = 1900-1979
all kinds, both views, and iwrongf = 2000-2059 wrong front (added unseen in round 12 for the
final check of that test's rising-surface window, after pmix / hwrongf had been looked at);
smix = 2100-2179 all kinds, both views (added unseen in round 13, built as kmix, for the final
check of that round's change); tmix = 2200-2279 all kinds, both views (added unseen in round 13
for the final check of the row-chain change, after smix had been run); umix = 2300-2379 all
kinds, both views (added unseen in round 14, built as kmix, for the final check of that round's
change); vmix = 2400-2479 all kinds, both views, and spartial = 2500-2559 partial top vga
(added unseen in round 19 for the check of that round's change). Scenes are cached in
DIR/<set>.pkl (default: cellctl-boxes-compare in the temporary directory).
Old = cellctl/vision/boxes.py + boxsupport.py from `git show REV:...`, loaded as temp modules.
Counts by bench/boxes.evaluate after the support check, as the bench does.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import pickle
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))
sys.path.insert(0, ROOT)
import open3d as o3d  # noqa: E402

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
import synth_pallet as sp  # noqa: E402
import boxes as bench  # noqa: E402  (bench/boxes.py)
from cellctl.vision import boxes as new_boxes  # noqa: E402
from cellctl.vision import boxsupport as new_sup  # noqa: E402

KINDS = ["stack", "touching", "interlock", "partial", "stray", "wrong", "empty"]
CACHE = os.path.join(tempfile.gettempdir(), "cellctl-boxes-compare")


def load_rev(rev):
    os.makedirs(CACHE, exist_ok=True)
    mods = []
    for name in ("boxes", "boxsupport"):
        src = subprocess.check_output(["git", "-C", ROOT, "show", f"{rev}:cellctl/vision/{name}.py"])
        path = os.path.join(CACHE, f"old_{name}_{rev}.py")
        with open(path, "wb") as f:
            f.write(src)
        spec = importlib.util.spec_from_file_location(f"old_{name}_{rev}", path)
        m = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = m
        spec.loader.exec_module(m)
        mods.append(m)
    return mods


# sets of every kind (KINDS by seed), a top and a front view of each seed: label prefix, seeds
MIXED = {"held": ("h", 200, 240), "fmix": ("m", 800, 870), "nmix": ("n", 900, 980), "kmix": ("k", 1000, 1080),
         "lmix": ("l", 1300, 1380), "mmix": ("o", 1400, 1480), "nmix2": ("u", 1500, 1580),
         "pmix": ("q", 1700, 1780), "rmix": ("j", 1900, 1980), "smix": ("z", 2100, 2180),
         "tmix": ("y", 2200, 2280), "umix": ("g", 2300, 2380), "vmix": ("a", 2400, 2480)}
# wrong-size cartons, front views
WRONG_FRONT = {"wrongf": ("w", 400, 430), "fwrongf": ("x", 700, 730), "gwrongf": ("v", 1600, 1660),
               "hwrongf": ("w", 1800, 1860), "iwrongf": ("i", 2000, 2060)}
# partial top layers, overhead, 640x480
PARTIAL = {"partial": ("p", 100, 160), "fpartial": ("q", 600, 660), "kpartial": ("r", 1100, 1160),
           "spartial": ("b", 2500, 2560)}


def set_specs(name):
    """list of (label, seed, make_scene keywords)."""
    if name in ("0", "1", "2", "3"):
        return None  # sequential rng: generated together
    if name == "fresh":
        return [(f"f{s}", s, dict(kind=KINDS[(s - 500) % 7], view=("top", "front")[((s - 500) // 7) % 2])) for s in range(500, 580)]
    if name in MIXED:
        c, a, b = MIXED[name]
        return [(f"{c}{s}{v[0]}", s, dict(kind=KINDS[s % 7], view=v)) for s in range(a, b) for v in ("top", "front")]
    if name in WRONG_FRONT:
        c, a, b = WRONG_FRONT[name]
        return [(f"{c}{s}", s, dict(kind="wrong", view="front")) for s in range(a, b)]
    if name in PARTIAL:
        c, a, b = PARTIAL[name]
        return [(f"{c}{s}", s, dict(kind="partial", view="top", camera="vga")) for s in range(a, b)]
    raise SystemExit(f"unknown set {name}")


def scenes(name):
    os.makedirs(CACHE, exist_ok=True)
    path = f"{CACHE}/{name}.pkl"
    if os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    out = []
    if name in ("0", "1", "2", "3"):
        rng = np.random.default_rng(int(name))
        for k, (kind, view, cam) in enumerate(bench.scene_plan(35, 7)):
            out.append((f"s{name}.{k}", sp.make_scene(rng, kind=kind, view=view, camera=cam)))
    else:
        for lab, s, kw in set_specs(name):
            out.append((lab, sp.make_scene(np.random.default_rng(s), **kw)))
    with open(path, "wb") as f:
        pickle.dump(out, f)
    return out


def run(mods, sc):
    bx, sup = mods
    c0, t0 = time.process_time(), time.perf_counter()
    dets = bx.detect_boxes(sc.depth, sc.intr, sc.box_size, T_base_camera=sc.T_base_camera)
    kept = sup.verify_support(dets, sc.depth, sc.intr, T_base_camera=sc.T_base_camera, box_size=sc.box_size).kept
    return kept, (time.process_time() - c0) * 1e3, (time.perf_counter() - t0) * 1e3


def sig(dets):
    return [(np.round(d.T, 9).tolist(), round(float(d.score), 9)) for d in dets]


def summ(rs):
    m = bench.pooled(rs)
    tp, fp = m["tp"], m["fp"]
    return (f"prec {m['precision']:.2%} ({tp}/{tp + fp}) rec {m['recall']:.2%} ({m['found']}/{m['req']}) "
            f"fp {fp} ce95 {bench.pc(m['centre_mm'], 95):.2f} yaw95 {bench.pc(m['yaw'], 95):.2f}")


def main():
    global CACHE
    ap = argparse.ArgumentParser()
    ap.add_argument("--rev", default="HEAD")
    ap.add_argument("--sets", default="0,1,2,3,held")
    ap.add_argument("--vga-only", action="store_true")
    ap.add_argument("--view", default=None)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--only-new", action="store_true", help="do not run the old revision")
    ap.add_argument("--list", action="store_true", help="print per-scene misses / fps of the new revision")
    ap.add_argument("--cache", default=CACHE, help="folder for the generated scenes and old modules")
    a = ap.parse_args()
    CACHE = a.cache
    old = None if a.only_new else load_rev(a.rev)
    new = (new_boxes, new_sup)
    print(f"rev {a.rev} vs working tree; load {os.getloadavg()}", flush=True)
    tot_diff = 0
    cpu = {"old": [], "new": []}
    for name in a.sets.split(","):
        scs = scenes(name)
        if a.vga_only:
            scs = [(l, s) for l, s in scs if s.intr.width == 640]
        if a.view:
            scs = [(l, s) for l, s in scs if s.view == a.view]
        ro, rn, ndiff = [], [], 0
        for lab, sc in scs:
            res = {}
            order = [("old", old), ("new", new)] if old else [("new", new)]
            for rep in range(a.reps):
                for nm, mods in (order if rep % 2 == 0 else order[::-1]):
                    dets, c, w = run(mods, sc)
                    if sc.intr.width == 640:
                        cpu[nm].append(c)
                    res[nm] = dets
            en = bench.evaluate(res["new"], sc)
            rn.append(en)
            if old:
                eo = bench.evaluate(res["old"], sc)
                ro.append(eo)
                if sig(res["old"]) != sig(res["new"]):
                    ndiff += 1
                    print(f"  DIFF {lab} {sc.kind} {sc.view} size {sc.box_size}: req {en['req']} "
                          f"found {eo['found']} -> {en['found']}, fp {eo['fp']} -> {en['fp']}, "
                          f"n {len(res['old'])} -> {len(res['new'])}", flush=True)
            if a.list and (en["found"] < en["req"] or en["fp"]):
                print(f"  new {lab} {sc.kind} {sc.view} size {sc.box_size}: req {en['req']} found {en['found']} fp {en['fp']}", flush=True)
        tot_diff += ndiff
        if old:
            print(f"set {name} ({len(scs)} scenes): {ndiff} differ | old {summ(ro)} | new {summ(rn)}", flush=True)
        else:
            print(f"set {name} ({len(scs)} scenes): new {summ(rn)}", flush=True)
    for nm in cpu:
        if cpu[nm]:
            c = np.array(cpu[nm])
            print(f"CPU 640x480 {nm}: p50 {np.median(c):.1f} ms mean {c.mean():.1f} ms (n {len(c)})")
    if old and cpu["old"]:
        print(f"ratio new/old p50 {np.median(cpu['new']) / np.median(cpu['old']):.3f} "
              f"mean {np.mean(cpu['new']) / np.mean(cpu['old']):.3f}")
    print(f"total scenes differing: {tot_diff}; load {os.getloadavg()}")


if __name__ == "__main__":
    main()
