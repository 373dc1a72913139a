"""`cellctl mesh`: surface reconstruction of a cloud and export to PLY / STL / OBJ / DXF."""
from __future__ import annotations

import time
from pathlib import Path

from cellctl.commands import check_writable, emit_json, fail, finite


def add_arguments(p) -> None:
    p.add_argument("cloud", help="object cloud (.pcd/.ply), e.g. merged views")
    p.add_argument("--out", required=True, help="output mesh: .ply, .stl, .obj or .dxf (3DFACE)")
    p.add_argument("--method", choices=("poisson", "ball_pivoting"), default="poisson",
                   help="surface reconstruction (default poisson)")
    p.add_argument("--depth", type=int, default=8, help="Poisson octree depth (default 8)")
    p.add_argument("--hole-size", type=float, default=None,
                   help="fill holes with a boundary shorter than this, metres (default 10 x point spacing; 0 = off)")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto", help="cloud file units (default auto)")
    p.add_argument("--dxf-units", choices=("mm", "m"), default="mm", help="DXF coordinate units (default mm)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _fail(args, msg: str) -> int:
    return fail("mesh", msg, as_json=args.json)


def run(args) -> int:
    from cellctl.vision import io as vio
    from cellctl.vision.mesh import MESH_FORMATS, boundary_edges, reconstruct, write_mesh

    t0 = time.perf_counter()
    out = Path(args.out)
    if out.suffix.lower() not in MESH_FORMATS:
        return _fail(args, f"--out must end in one of {', '.join(MESH_FORMATS)}")
    if not 1 <= args.depth <= 14:
        return _fail(args, "--depth must be within 1..14")
    if args.hole_size is not None and not (finite(args.hole_size) and args.hole_size >= 0):
        return _fail(args, "--hole-size must be >= 0 (metres)")
    why = check_writable(out)
    if why:
        return _fail(args, f"--out {why}")
    try:
        with vio.quiet_stdout():
            cloud = vio.read_cloud(args.cloud, args.units)
    except vio.CloudIOError as e:
        return _fail(args, str(e))
    try:
        with vio.quiet_stdout():
            mesh = reconstruct(cloud.points, cloud.normals, method=args.method, depth=args.depth,
                               hole_size=args.hole_size)
            out.parent.mkdir(parents=True, exist_ok=True)
            write_mesh(out, mesh, dxf_units=args.dxf_units)
    except OSError as e:
        return _fail(args, f"cannot write {out}: {e.strerror or e}")
    except ValueError as e:
        return _fail(args, str(e))
    res = {"out": str(out), "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
           "boundary_edges": boundary_edges(mesh), "watertight": bool(mesh.is_watertight()),
           "area": round(float(mesh.get_surface_area()), 9), "method": args.method,
           "time_ms": round(1000 * (time.perf_counter() - t0), 1)}
    if args.json:
        emit_json(res)
    else:
        print(f"{res['triangles']} triangles, {res['vertices']} vertices -> {out}")
    return 0
