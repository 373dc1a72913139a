"""`cellctl segment`: split a scene into object clusters (planes removed, touching objects split)."""
from __future__ import annotations

import re
import time
from pathlib import Path

from cellctl.commands import check_writable, dumps, emit_json, fail, finite


def add_arguments(p) -> None:
    p.add_argument("scene", help="scene cloud (.pcd/.ply)")
    p.add_argument("--out", required=True, help="directory for cluster_NNN.ply files and summary.json")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto", help="file units (default auto)")
    p.add_argument("--voxel", type=float, default=0.005, help="sampling step, metres (default 0.005)")
    p.add_argument("--tolerance", type=float, default=0.015, help="Euclidean clustering gap, metres (default 0.015)")
    p.add_argument("--plane-distance", type=float, default=0.01, help="plane inlier band, metres (default 0.01)")
    p.add_argument("--planes", type=int, default=2, help="support planes to remove at most (default 2)")
    p.add_argument("--min-points", type=int, default=50, help="smallest cluster, in sampled points (default 50)")
    p.add_argument("--no-split", action="store_true", help="plain Euclidean clustering (no split of touching objects)")
    p.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="camera position in the scene's frame, metres (default: the PCD VIEWPOINT header when "
                        "it is not the identity, the origin for an organized cloud, else estimated)")


def _pcd_viewpoint(path: str) -> tuple[float, float, float] | None:
    """Sensor position from a PCD header's VIEWPOINT (tx ty tz qw qx qy qz, file units); None when
    the file is not a PCD, has no VIEWPOINT or the default identity one (no information)."""
    if not path.lower().endswith(".pcd"):
        return None
    try:
        with open(path, "rb") as f:
            for _ in range(64):
                line = f.readline().decode("ascii", errors="replace").split()
                if not line or line[0].upper() == "DATA":
                    return None
                if line[0].upper() == "VIEWPOINT" and len(line) >= 4:
                    t = tuple(float(v) for v in line[1:4])
                    return None if t == (0.0, 0.0, 0.0) else t
    except (OSError, ValueError):
        return None
    return None


def _viewpoint(args, cloud):
    """Camera position (metres, scene frame) for orienting normals, or None when unknown."""
    if args.viewpoint is not None:
        return tuple(args.viewpoint)
    vp = _pcd_viewpoint(str(args.scene))
    if vp is not None:
        return tuple(cloud.scale * v for v in vp)
    if cloud.organized_shape is not None:
        return (0.0, 0.0, 0.0)
    return None


def _fail(args, msg: str) -> int:
    return fail("segment", msg, as_json=args.json)


def run(args) -> int:
    from cellctl.vision import io as vio
    from cellctl.vision.regions import SegmentationParams, segment_scene

    t0 = time.perf_counter()
    for name in ("voxel", "tolerance", "plane_distance"):
        if not (finite(getattr(args, name)) and getattr(args, name) > 0):
            return _fail(args, f"--{name.replace('_', '-')} must be > 0 (metres)")
    if args.planes < 0 or args.min_points < 1:
        return _fail(args, "--planes must be >= 0 and --min-points >= 1")
    if args.viewpoint is not None and not all(finite(v) for v in args.viewpoint):
        return _fail(args, "--viewpoint must be three finite numbers (metres)")
    why = check_writable(args.out, directory=True)
    if why:
        return _fail(args, f"--out {why}")
    try:
        with vio.quiet_stdout():
            cloud = vio.read_cloud(args.scene, args.units)
    except vio.CloudIOError as e:
        return _fail(args, str(e))
    out = Path(args.out)
    params = SegmentationParams(voxel=args.voxel, tolerance=args.tolerance, plane_distance=args.plane_distance,
                                max_planes=args.planes, min_points=args.min_points, split=not args.no_split,
                                viewpoint=_viewpoint(args, cloud))
    try:
        with vio.quiet_stdout():
            segs, _labels, planes = segment_scene(cloud.points, params)
    except ValueError as e:
        return _fail(args, str(e))
    clusters = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        with vio.quiet_stdout():
            for k, s in enumerate(segs):
                f = out / f"cluster_{k:03d}.ply"
                cols = cloud.colors[s.indices] if cloud.colors is not None else None
                vio.write_cloud(f, cloud.points[s.indices], colors=cols)
                clusters.append({"file": str(f), **s.to_json()})
        # cluster files of an earlier run into the same directory that this run did not rewrite
        for f in out.glob("cluster_*.ply"):
            if re.fullmatch(r"cluster_\d{3,}\.ply", f.name) and int(f.stem[8:]) >= len(segs):
                f.unlink()
    except (OSError, vio.CloudIOError) as e:
        return _fail(args, f"cannot write to {out}: {getattr(e, 'strerror', None) or e}")
    summary = {"clusters": clusters,
               "planes": [{"normal": pl.normal.round(6).tolist(), "d": round(pl.d, 6),
                           "points": int(len(pl.inliers))} for pl in planes],
               "viewpoint": list(params.viewpoint) if params.viewpoint is not None else None,
               "time_ms": round(1000 * (time.perf_counter() - t0), 1)}
    try:
        (out / "summary.json").write_text(dumps(summary, indent=1))
    except OSError as e:
        return _fail(args, f"cannot write {out / 'summary.json'}: {e.strerror or e}")
    if args.json:
        emit_json(summary)
    else:
        print(f"{len(clusters)} cluster(s), {len(planes)} plane(s) removed -> {out}")
        for c in clusters:
            print(f"  {Path(c['file']).name}: {c['points']} points, extent {c['extent']}")
    return 0
