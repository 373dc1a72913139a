"""`cellctl measure`: minimal-volume oriented bounding box of a cloud (dimensions, centre, axes)."""
from __future__ import annotations

import time

from cellctl.commands import emit_json, fail, finite


def add_arguments(p) -> None:
    p.add_argument("cloud", help="object cloud (.pcd/.ply)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto", help="file units (default auto)")
    p.add_argument("--largest-cluster", type=float, default=None, metavar="TOL",
                   help="measure only the largest Euclidean cluster (gap TOL metres), dropping stray points")


def _fail(args, msg: str) -> int:
    return fail("measure", msg, as_json=args.json)


def run(args) -> int:
    from cellctl.vision import io as vio
    from cellctl.vision.measure import minimal_box

    t0 = time.perf_counter()
    if args.largest_cluster is not None and not (finite(args.largest_cluster) and args.largest_cluster > 0):
        return _fail(args, "--largest-cluster must be > 0 (metres)")
    try:
        with vio.quiet_stdout():
            cloud = vio.read_cloud(args.cloud, args.units)
    except vio.CloudIOError as e:
        return _fail(args, str(e))
    P = cloud.points
    if args.largest_cluster is not None:
        from cellctl.vision.segment import dominant_cluster

        idx = dominant_cluster(P, args.largest_cluster, min_points=4)
        if len(idx) < 4:
            return _fail(args, "no cluster of at least 4 points")
        P = P[idx]
    try:
        with vio.quiet_stdout():
            box, pca = minimal_box(P)
    except ValueError as e:
        return _fail(args, str(e))
    out = {**box.to_json(), "points": int(len(P)),
           "pca": {"dimensions": pca.dimensions.round(9).tolist(), "volume": round(pca.volume, 12)},
           "time_ms": round(1000 * (time.perf_counter() - t0), 1)}
    if args.json:
        emit_json(out)
    else:
        d = box.dimensions * 1000
        print(f"box {d[0]:.1f} x {d[1]:.1f} x {d[2]:.1f} mm ({box.method}), volume {box.volume * 1e6:.1f} cm3, "
              f"PCA box {pca.volume * 1e6:.1f} cm3; centre {box.centre.round(4).tolist()} m")
    return 0
