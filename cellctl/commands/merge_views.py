"""`cellctl merge-views`: register several scans of one object and merge them into one model cloud."""
from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np

log = logging.getLogger("cellctl.merge_views")


def add_arguments(p) -> None:
    p.add_argument("views", nargs="+", help="view clouds (.pcd/.ply), the first one defines the model frame")
    p.add_argument("--out", required=True,
                   help="merged model cloud to write (.ply/.pcd), in the units of the first view's file")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto", help="units of the view files")
    p.add_argument("--voxel", type=float, default=None,
                   help="registration voxel, metres (default: first view's diameter / 40)")
    p.add_argument("--out-voxel", type=float, default=None,
                   help="voxel of the merged cloud, metres (default: voxel / 4; 0 keeps every point)")
    p.add_argument("--min-fitness", type=float, default=0.3,
                   help="pairs below this fitness are not used as pose-graph edges")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args) -> int:
    from cellctl.vision.io import CloudIOError, quiet_stdout, read_cloud, write_cloud

    if len(args.views) < 2:
        print("cellctl merge-views: need at least two views", file=sys.stderr)
        return 2
    if not str(args.out).lower().endswith((".ply", ".pcd")):
        print("cellctl merge-views: --out must end in .ply or .pcd", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        views = [read_cloud(v, units=args.units) for v in args.views]
    except CloudIOError as e:
        print(f"cellctl merge-views: {e}", file=sys.stderr)
        return 2
    for v in views:
        if args.units == "auto":
            print(f"cellctl merge-views: {v.path}: {v.unit_reason}", file=sys.stderr)
    with quiet_stdout():
        try:
            res = merge_views([v.points for v in views], voxel=args.voxel, out_voxel=args.out_voxel,
                              min_fitness=args.min_fitness, seed=args.seed)
        except ValueError as e:
            print(f"cellctl merge-views: {e}", file=sys.stderr)
            return 3
    # the merged model is written in the units of the first view's file (millimetre views give a
    # millimetre model that overlays them); the transforms stay in metres
    unit, scale = views[0].unit, views[0].scale
    if any(v.unit != unit for v in views[1:]):
        print(f"cellctl merge-views: views in different units; the model is written in {unit} like "
              f"{views[0].path}", file=sys.stderr)
    cloud = res["cloud"]
    if scale != 1.0:
        from cellctl.vision.io import _o3d

        o3d = _o3d()
        scaled = o3d.geometry.PointCloud(cloud)
        scaled.points = o3d.utility.Vector3dVector(np.asarray(cloud.points) / scale)
        cloud = scaled
    try:
        write_cloud(args.out, cloud)
    except CloudIOError as e:
        print(f"cellctl merge-views: {e}", file=sys.stderr)
        return 2
    ms = (time.perf_counter() - t0) * 1000
    out = {"out": str(args.out), "unit": unit, "views": len(views), "points": int(len(res["cloud"].points)),
           "T_model_view": [[[float(x) for x in r] for r in T] for T in res["poses"]],
           "edges": res["edges"], "time_ms": round(ms, 1)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"wrote {out['points']} points ({unit}) from {len(views)} views to {args.out} ({ms:.0f} ms)")
        for e in res["edges"]:
            print(f"  view {e['source']} -> {e['target']}: fitness {e['fitness']:.2f} rmse {e['rmse'] * 1000:.2f} mm"
                  f"{'' if e['used'] else ' (not used)'}")
    return 0


def merge_views(views, *, voxel: float | None = None, out_voxel: float | None = None, min_fitness: float = 0.3,
                seed: int = 0) -> dict:
    """Register views (list of N x 3 arrays, metres) pairwise (FPFH + RANSAC + ICP, every pair),
    optimise an Open3D pose graph (view 0 fixed; uncertain loop-closure edges pruned when they
    disagree), and merge. Returns {"poses": [T_model_view], "cloud": PointCloud, "edges": [...]}.
    Raises ValueError when some view cannot be connected to the others."""
    from cellctl.vision.io import _o3d, to_o3d
    from cellctl.vision.preprocess import diameter, estimate_normals, voxel_down
    from cellctl.vision.register import LocateOptions, locate

    o3d = _o3d()
    reg = o3d.pipelines.registration
    n = len(views)
    D = diameter(views[0])
    v = voxel or D / 40.0
    clouds = [estimate_normals(voxel_down(to_o3d(p), v / 2), v, orient="none") for p in views]
    edges = []
    opt = LocateOptions(voxel=v, clusters=0, remove_planes=False, seed=seed, hypotheses=2)
    for i in range(n):
        for j in range(i + 1, n):
            # T_i_j: view j in the frame of view i
            try:
                r = locate(views[j], views[i], options=opt)
            except ValueError:
                continue
            fit, rmse = r.quality["fitness"], r.rmse
            T = r.T_scene_model
            info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 1.5 * v, T)
            edges.append({"source": j, "target": i, "T": T, "fitness": float(fit), "rmse": float(rmse),
                          "info": info, "used": fit >= min_fitness})
    # spanning tree for the initial poses (best-fitting edges first)
    poses: list = [None] * n
    poses[0] = np.eye(4)
    good = sorted([e for e in edges if e["used"]], key=lambda e: -e["fitness"])
    changed = True
    while changed:
        changed = False
        for e in good:
            s, t = e["source"], e["target"]
            if poses[t] is not None and poses[s] is None:
                poses[s] = poses[t] @ e["T"]
                changed = True
            elif poses[s] is not None and poses[t] is None:
                poses[t] = poses[s] @ np.linalg.inv(e["T"])
                changed = True
    missing = [k for k in range(n) if poses[k] is None]
    if missing:
        raise ValueError(f"views {missing} could not be registered to the others (fitness < {min_fitness})")
    graph = reg.PoseGraph()
    for k in range(n):
        graph.nodes.append(reg.PoseGraphNode(poses[k]))
    for e in good:
        s, t = e["source"], e["target"]
        # Open3D edge (source=s, target=t) carries T_t_s; odometry edges (adjacent views) certain
        graph.edges.append(reg.PoseGraphEdge(s, t, e["T"], e["info"], uncertain=abs(s - t) != 1))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=1.5 * v, edge_prune_threshold=0.25,
                                          reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    T0inv = np.linalg.inv(np.asarray(graph.nodes[0].pose))
    out_poses = [T0inv @ np.asarray(nd.pose) for nd in graph.nodes]
    merged = o3d.geometry.PointCloud()
    for k in range(n):
        merged += to_o3d(views[k]).transform(out_poses[k])
    ov = v / 4 if out_voxel is None else out_voxel
    if ov > 0:
        merged = voxel_down(merged, ov)
    merged = estimate_normals(merged, max(2 * ov, v), orient="outward")
    return {"poses": out_poses, "cloud": merged,
            "edges": [{k: e[k] for k in ("source", "target", "fitness", "rmse", "used")} for e in edges]}
