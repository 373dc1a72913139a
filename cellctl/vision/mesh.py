"""Surface reconstruction of scanned objects (Poisson, ball pivoting), small-hole filling and CAD
export (PLY, STL, OBJ through Open3D; DXF with 3DFACE entities written here). Metres inside.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MESH_FORMATS = (".ply", ".stl", ".obj", ".dxf")
METHODS = ("poisson", "ball_pivoting")


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def _spacing(P: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    q = P if len(P) <= 5000 else P[np.random.default_rng(0).choice(len(P), 5000, replace=False)]
    d, _ = cKDTree(P).query(q, k=2)
    return float(np.median(d[:, 1]))


def reconstruct(points: np.ndarray, normals: np.ndarray | None = None, *, method: str = "poisson",
                depth: int = 8, density_quantile: float = 0.02, radii: list[float] | None = None,
                hole_size: float | None = None, viewpoint=None):
    """Triangle mesh of a cloud (N x 3 metres, optional normals).

    ``poisson``: screened Poisson at octree ``depth``; vertices whose density is in the lowest
    ``density_quantile`` (surface invented far from data) are removed and the mesh is cropped to
    the cloud's bounds. ``ball_pivoting``: balls of ``radii`` metres (default 1.5, 3, 6 x the
    median point spacing). Missing normals are estimated (towards ``viewpoint`` when given, else
    outwards). Holes with a boundary shorter than ``hole_size`` metres (default 10 x spacing) are
    filled. Raises ValueError for bad input."""
    o3d = _o3d()
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(P).all(1)
    P = P[keep]
    if len(P) < 10:
        raise ValueError(f"need at least 10 finite points, got {len(P)}")
    h = _spacing(P)
    if h <= 0:
        raise ValueError("points are all identical")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if normals is not None and len(normals) == len(keep):
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64)[keep])
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * h, max_nn=30))
        if viewpoint is not None:
            pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=float))
        else:
            try:
                pcd.orient_normals_consistent_tangent_plane(12)
            except RuntimeError:
                pass
            n = np.asarray(pcd.normals)
            if np.mean(np.sum((P - P.mean(0)) * n, axis=1) < 0) > 0.5:
                pcd.normals = o3d.utility.Vector3dVector(-n)
    if method == "poisson":
        # one solver thread: the multi-threaded solver sums in a varying order, so the same
        # cloud gave slightly different meshes from run to run
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(depth), n_threads=1)
        dens = np.asarray(dens)
        if len(dens) and density_quantile > 0:
            mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
        bb = pcd.get_axis_aligned_bounding_box()
        bb = o3d.geometry.AxisAlignedBoundingBox(bb.min_bound - 2 * h, bb.max_bound + 2 * h)
        mesh = mesh.crop(bb)
    else:
        r = radii or [1.5 * h, 3 * h, 6 * h]
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, o3d.utility.DoubleVector(r))
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_duplicated_vertices()
    mesh.remove_non_manifold_edges()
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise ValueError(f"{method} produced no triangles (cloud too sparse or flat?)")
    mesh = fill_holes(mesh, hole_size if hole_size is not None else 10 * h)
    mesh.compute_vertex_normals()
    mesh.compute_triangle_normals()
    return mesh


def fill_holes(mesh, hole_size: float):
    """Close boundary loops shorter than ``hole_size`` metres (Open3D tensor ``fill_holes``)."""
    o3d = _o3d()
    if hole_size <= 0:
        return mesh
    try:
        t = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
        filled = t.fill_holes(hole_size=float(hole_size)).to_legacy()
        if len(filled.triangles) >= len(mesh.triangles):
            return filled
    except (RuntimeError, ValueError) as e:  # fill_holes needs a manifold mesh; keep the original otherwise
        log.info("hole filling skipped: %s", e)
    return mesh


def boundary_edges(mesh) -> int:
    """Number of edges used by exactly one triangle (0 for a closed mesh)."""
    T = np.asarray(mesh.triangles)
    if len(T) == 0:
        return 0
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    _, c = np.unique(e, axis=0, return_counts=True)
    return int((c == 1).sum())


def write_dxf(path, vertices: np.ndarray, triangles: np.ndarray, *, units: str = "mm", layer: str = "0") -> None:
    """Write triangles as DXF (R12 ASCII) 3DFACE entities; coordinates in ``units`` ("mm" or "m")
    converted from metres, with $INSUNITS set accordingly (4 = mm, 6 = m)."""
    if units not in ("mm", "m"):
        raise ValueError("units must be 'mm' or 'm'")
    s = 1000.0 if units == "mm" else 1.0
    V = np.asarray(vertices, dtype=np.float64) * s
    T = np.asarray(triangles, dtype=np.int64)
    out = ["0", "SECTION", "2", "HEADER", "9", "$ACADVER", "1", "AC1009", "9", "$INSUNITS", "70",
           "4" if units == "mm" else "6", "0", "ENDSEC", "0", "SECTION", "2", "ENTITIES"]
    for tri in T:
        a, b, c = V[tri[0]], V[tri[1]], V[tri[2]]
        out += ["0", "3DFACE", "8", layer]
        for k, p in enumerate((a, b, c, c)):   # the 4th corner repeats the 3rd: a triangle
            out += [str(10 + k), f"{p[0]:.6f}", str(20 + k), f"{p[1]:.6f}", str(30 + k), f"{p[2]:.6f}"]
    out += ["0", "ENDSEC", "0", "EOF"]
    Path(path).write_text("\n".join(out) + "\n")


def read_dxf_faces(path) -> tuple[np.ndarray, str]:
    """3DFACE corners of a DXF (F x 4 x 3 in file units) and the $INSUNITS code as a string."""
    lines = Path(path).read_text().splitlines()
    pairs = list(zip(lines[0::2], lines[1::2]))
    faces, cur, units = [], None, ""
    for i, (code, val) in enumerate(pairs):
        code = code.strip()
        val = val.strip()
        if code == "9" and val == "$INSUNITS" and i + 1 < len(pairs):
            units = pairs[i + 1][1].strip()
        if code == "0":
            if cur is not None:
                faces.append(cur)
            cur = np.zeros((4, 3)) if val == "3DFACE" else None
        elif cur is not None and code.isdigit() and 10 <= int(code) <= 33 and int(code) % 10 <= 3:
            cur[int(code) % 10, int(code) // 10 - 1] = float(val)
    return np.asarray(faces).reshape(-1, 4, 3), units


def write_mesh(path, mesh, *, dxf_units: str = "mm") -> None:
    """Write a mesh (metres) to .ply/.stl/.obj (Open3D) or .dxf (3DFACE). Raises ValueError."""
    o3d = _o3d()
    p = Path(path)
    suf = p.suffix.lower()
    if suf not in MESH_FORMATS:
        raise ValueError(f"{p}: unsupported mesh format {suf!r} (supported: {', '.join(MESH_FORMATS)})")
    if len(mesh.triangles) == 0:
        raise ValueError("refusing to write a mesh without triangles")
    if suf == ".dxf":
        write_dxf(p, np.asarray(mesh.vertices), np.asarray(mesh.triangles), units=dxf_units)
        return
    if not mesh.has_triangle_normals():
        mesh.compute_triangle_normals()
    if not o3d.io.write_triangle_mesh(str(p), mesh):
        raise ValueError(f"{p}: could not write")
