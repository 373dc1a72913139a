"""`cellctl merge-views`: register several scans of one object and merge them into one model cloud."""
from __future__ import annotations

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
    p.add_argument("--seed", type=int, default=0, help="RANSAC seed (identical inputs and seed, identical model)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args) -> int:
    from cellctl.vision.io import CloudIOError, quiet_stdout, read_cloud, write_cloud

    if len(args.views) < 2:
        print("cellctl merge-views: need at least two views", file=sys.stderr)
        return 2
    if not str(args.out).lower().endswith((".ply", ".pcd")):
        print("cellctl merge-views: --out must end in .ply or .pcd", file=sys.stderr)
        return 2
    from cellctl.commands import check_writable, emit_json, finite

    for name in ("voxel", "out_voxel"):
        v = getattr(args, name)
        if v is not None and not (finite(v) and v >= 0):
            print(f"cellctl merge-views: --{name.replace('_', '-')} must be a finite number >= 0 (metres)",
                  file=sys.stderr)
            return 2
    if not 0 <= args.seed < 2 ** 31:
        print("cellctl merge-views: --seed must be within 0..2147483647", file=sys.stderr)
        return 2
    if not 0.0 <= args.min_fitness <= 1.0:
        print("cellctl merge-views: --min-fitness must be within 0..1", file=sys.stderr)
        return 2
    why = check_writable(args.out)
    if why:
        print(f"cellctl merge-views: --out {why}", file=sys.stderr)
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
    except (CloudIOError, OSError) as e:
        print(f"cellctl merge-views: {e}", file=sys.stderr)
        return 2
    ms = (time.perf_counter() - t0) * 1000
    out = {"out": str(args.out), "unit": unit, "views": len(views), "points": len(res["cloud"].points),
           "T_model_view": [[[float(x) for x in r] for r in T] for T in res["poses"]],
           "edges": res["edges"], "time_ms": round(ms, 1)}
    if args.json:
        emit_json(out)
    else:
        print(f"wrote {out['points']} points ({unit}) from {len(views)} views to {args.out} ({ms:.0f} ms)")
        for e in res["edges"]:
            print(f"  view {e['source']} -> {e['target']}: fitness {e['fitness']:.2f} rmse {e['rmse'] * 1000:.2f} mm"
                  f"{'' if e['used'] else ' (not used)'}")
    return 0


def merge_views(views, *, voxel: float | None = None, out_voxel: float | None = None, min_fitness: float = 0.3,
                seed: int = 0) -> dict:
    """Register views (list of N x 3 arrays, metres) pairwise (FPFH + RANSAC + ICP, every pair),
    drop pairs that fit below ``min_fitness`` or, for views in their camera frames, put one view's
    surface in the other camera's free space (``MAX_PAIR_VIOLATION``), pose the views along a
    maximum-fitness spanning tree, drop edges that disagree with it (loop closure,
    ``LOOP_MAX_DEG`` / ``LOOP_MAX_VOXELS``), optimise an Open3D pose graph (view 0 fixed) and merge. Returns {"poses": [T_model_view], "cloud": PointCloud, "edges": [...]}.
    Raises ValueError when some view cannot be connected to the others. Open3D runs on one thread
    inside: identical inputs give bit-identical poses and model."""
    from cellctl.vision.preprocess import open3d_threads

    with open3d_threads(1):
        return _merge_views(views, voxel=voxel, out_voxel=out_voxel, min_fitness=min_fitness, seed=seed)


def _merge_views(views, *, voxel, out_voxel, min_fitness, seed) -> dict:
    """``merge_views``' body."""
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
    # a pair whose registration lets one view's camera-facing surface stand clearly in front of
    # what the other camera saw (it looked through it) is wrong however well it fits
    for e in edges:
        s_, t_ = e["source"], e["target"]
        e["free_space_violation"] = _pair_violation(clouds[s_], clouds[t_], views[s_], views[t_], e["T"], v)
        if e["free_space_violation"] > MAX_PAIR_VIOLATION:
            e["used"] = False
    good = [e for e in edges if e["used"]]
    poses = _spanning_tree_poses(n, good)
    missing = [k for k in range(n) if poses[k] is None]
    if missing:
        raise ValueError(f"views {missing} could not be registered to the others (fitness < {min_fitness})")
    # loop closure: every other edge must agree with the poses the tree gives; one that does not
    # (a flipped match of a near-symmetric view) is left out of the pose graph
    good = [e for e in good if not _loop_inconsistent(poses, e, views, v)]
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
    out_poses = [np.eye(4)] + [T0inv @ np.asarray(nd.pose) for nd in graph.nodes[1:]]   # view 0 is the model frame
    merged = o3d.geometry.PointCloud()
    for k in range(n):
        merged += to_o3d(views[k]).transform(out_poses[k])
    ov = v / 4 if out_voxel is None else out_voxel
    if ov > 0:
        merged = voxel_down(merged, ov)
    merged = estimate_normals(merged, max(2 * ov, v), orient="outward")
    return {"poses": out_poses, "cloud": merged,
            "edges": [{**{k: e[k] for k in ("source", "target", "fitness", "rmse", "used")},
                       "free_space_violation": float(e.get("free_space_violation", 0.0)),
                       "inconsistent": bool(e.get("inconsistent", False))} for e in edges]}


# loop closure tolerance: an edge off the spanning tree's poses by more than this is inconsistent
LOOP_MAX_DEG = 5.0
LOOP_MAX_VOXELS = 1.5
# a pair with more than this share of one view's camera-facing points in the other's free space
MAX_PAIR_VIOLATION = 0.1


def _spanning_tree_poses(n: int, edges: list) -> list:
    """T_0_k for every view reachable from view 0 (None otherwise) along a maximum-fitness
    spanning tree (Prim: each step adds the best-fitting edge from a posed view to a new one);
    the edges taken get ``tree`` = True. Edge "T" maps its source view into its target view."""
    poses: list = [None] * n
    poses[0] = np.eye(4)
    while True:
        cand = [e for e in edges if (poses[e["source"]] is None) != (poses[e["target"]] is None)]
        if not cand:
            return poses
        e = max(cand, key=lambda e_: e_["fitness"])
        s, t = e["source"], e["target"]
        if poses[t] is not None:
            poses[s] = poses[t] @ e["T"]
        else:
            poses[t] = poses[s] @ np.linalg.inv(e["T"])
        e["tree"] = True


def _loop_inconsistent(poses: list, e: dict, views, voxel: float) -> bool:
    """True (and the edge marked unused and ``inconsistent``, with a warning) when an edge off the
    spanning tree moves its source view by more than ``LOOP_MAX_DEG`` or ``LOOP_MAX_VOXELS``
    voxels (mean point displacement) from where the tree's poses put it."""
    if e.get("tree"):
        return False
    T_pred = np.linalg.inv(poses[e["target"]]) @ poses[e["source"]]
    ang, dist = _pose_gap(T_pred, e["T"], views[e["source"]])
    if ang <= LOOP_MAX_DEG and dist <= LOOP_MAX_VOXELS * voxel:
        return False
    e["used"] = False
    e["inconsistent"] = True
    log.warning("view %d -> %d disagrees with the other views by %.1f deg / %.1f mm: left out",
                e["source"], e["target"], ang, dist * 1000.0)
    return True


def _pose_gap(Ta, Tb, points) -> tuple[float, float]:
    """(rotation angle deg, mean displacement of ``points`` m) between two poses of one view."""
    from cellctl.geometry import rotation_angle

    E = np.linalg.inv(Ta) @ Tb
    P = np.asarray(points, dtype=float)
    P = P[:: max(1, len(P) // 2000)]
    d = P @ E[:3, :3].T + E[:3, 3] - P
    return float(np.degrees(rotation_angle(E[:3, :3]))), float(np.linalg.norm(d, axis=1).mean())


def _pair_violation(cloud_s, cloud_t, pts_s, pts_t, T_t_s, voxel: float) -> float:
    """Free-space violation of a registered pair of camera views (each in its own camera frame,
    camera at the origin): the larger of both directions' shares of camera-facing points lying
    more than 2 voxels in front of what the other camera saw (quality.free_space_violation);
    0 when either view is not in a camera frame."""
    from cellctl.vision import quality as Q
    from cellctl.vision.preprocess import points_of
    from cellctl.vision.register import orient_auto

    if orient_auto(cloud_s) != "viewpoint" or orient_auto(cloud_t) != "viewpoint":
        return 0.0
    out = 0.0
    for c, other, T in ((cloud_s, pts_t, T_t_s), (cloud_t, pts_s, np.linalg.inv(T_t_s))):
        P = points_of(c)
        N = np.asarray(c.normals)
        N = np.where(np.sum(N * -P, axis=1, keepdims=True) < 0, -N, N)
        out = max(out, Q.free_space_violation(P, N, other, T, 2.0 * voxel, pixel=voxel))
    return out
