"""Point-cloud and mesh file I/O (PCD, PLY, STL, OBJ) with unit handling: everything returned is in metres.

Public API (stable, imported by other vision modules):

- ``CloudIOError`` — bad input (unreadable, unsupported, empty, all-NaN); CLIs map it to exit 2.
- ``Cloud`` — points (N x 3 float64, metres) plus optional normals / colors, the unit decision,
  and for organized clouds (PCD HEIGHT > 1) the grid shape and each point's grid index.
- ``check_file(path)`` — refuses a PLY / PCD body shorter than its header (read_cloud / read_mesh run it).
- ``read_cloud(path, units="auto") -> Cloud`` — .pcd / .ply (vertices of a mesh PLY too) / .xyz.
- ``read_mesh(path, units="auto") -> open3d.geometry.TriangleMesh`` — .ply / .stl / .obj, metres.
- ``read_model(path, units="auto") -> (Cloud | None, TriangleMesh | None)`` — a mesh when the file
  has triangles, else a cloud.
- ``write_cloud(path, points, normals=None, colors=None, *, ascii=False)`` — .ply / .pcd;
  ``points`` may also be an ``open3d.geometry.PointCloud``.
- ``decide_units(points, units) -> (scale_to_m, unit, reason)`` — the "auto" rule.
- ``to_o3d(points, normals=None, colors=None) -> open3d.geometry.PointCloud``.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CLOUD_SUFFIXES = (".pcd", ".ply", ".xyz", ".xyzn", ".pts")
MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off", ".gltf", ".glb")
UNITS = ("m", "mm", "auto")

# "auto": a cloud whose bounding-box diagonal or farthest coordinate exceeds this many file units
# is taken as millimetres. Cell scenes and workpieces in metres stay well below 20 (a 20 m scan),
# the same objects in millimetres are far above it (a 20 mm part).
AUTO_MM_THRESHOLD = 20.0


class CloudIOError(ValueError):
    """A point-cloud or mesh file could not be used: missing, unreadable, unsupported, empty or all-NaN."""


@dataclass
class Cloud:
    """A point cloud read from a file, in metres.

    ``points`` N x 3 float64 (finite only); ``normals`` N x 3 or None; ``colors`` N x 3 in [0, 1] or None.
    ``scale`` is the factor applied to the file's numbers (1.0 for metres, 0.001 for millimetres);
    ``unit`` the unit decided ("m" / "mm"); ``organized_shape`` (H, W) for organized PCD files, and
    then ``grid_index`` holds each point's row-major index in that grid (NaN pixels dropped)."""

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    scale: float = 1.0
    unit: str = "m"
    unit_reason: str = ""
    organized_shape: tuple[int, int] | None = None
    grid_index: np.ndarray | None = None
    path: str = ""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def to_o3d(self):
        """This cloud as an ``open3d.geometry.PointCloud`` (metres)."""
        return to_o3d(self.points, self.normals, self.colors)


@contextlib.contextmanager
def quiet_stdout():
    """Send C-level stdout (Open3D prints warnings there) to stderr, so a --json stdout stays clean."""
    try:
        sys.stdout.flush()
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    saved = os.dup(fd)
    try:
        os.dup2(sys.stderr.fileno(), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def to_o3d(points, normals=None, colors=None):
    """N x 3 arrays (metres) -> ``open3d.geometry.PointCloud``."""
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64).reshape(-1, 3)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64).reshape(-1, 3))
    return pcd


def decide_units(points: np.ndarray, units: str = "auto") -> tuple[float, str, str]:
    """Scale to metres for ``points`` given in ``units`` ("m", "mm" or "auto").

    Returns (scale, unit, reason). "auto" says millimetres when the bounding-box diagonal or the
    largest absolute coordinate exceeds ``AUTO_MM_THRESHOLD`` file units, else metres."""
    if units not in UNITS:
        raise CloudIOError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    if units == "m":
        return 1.0, "m", "units given as m"
    if units == "mm":
        return 0.001, "mm", "units given as mm"
    pts = np.asarray(points, dtype=np.float64)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0))) if len(pts) else 0.0
    far = float(np.abs(pts).max()) if len(pts) else 0.0
    what = f"auto: extent diagonal {diag:.4g}, farthest coordinate {far:.4g}: the larger"
    if max(diag, far) > AUTO_MM_THRESHOLD:
        return 0.001, "mm", f"{what} > {AUTO_MM_THRESHOLD:g} -> millimetres"
    return 1.0, "m", f"{what} <= {AUTO_MM_THRESHOLD:g} -> metres"


def _check_path(path, suffixes) -> Path:
    p = Path(path)
    if not p.exists():
        raise CloudIOError(f"{p}: no such file")
    if not p.is_file():
        raise CloudIOError(f"{p}: not a regular file")
    if p.suffix.lower() not in suffixes:
        raise CloudIOError(f"{p}: unsupported file type {p.suffix!r} (supported: {', '.join(suffixes)})")
    if p.stat().st_size == 0:
        raise CloudIOError(f"{p}: empty file")
    return p


def check_file(path) -> None:
    """Refuse (CloudIOError) a PLY or PCD file whose body is shorter than its header declares, or a
    PCD whose WIDTH x HEIGHT is not its POINTS: Open3D returns the points before a cut without an
    error. Other files, missing ones and headers the check does not understand are left to the
    reader. ``read_cloud`` and ``read_mesh`` run it."""
    from cellctl.frameio import FrameIOError, check_cloud_file

    try:
        check_cloud_file(path)
    except FrameIOError as e:
        raise CloudIOError(str(e)) from None


def _pcd_header(p: Path) -> dict:
    """Parse a PCD header (text lines up to DATA). Raises CloudIOError when it is not a PCD."""
    hdr: dict = {}
    with open(p, "rb") as f:
        for _ in range(64):
            raw = f.readline()
            if not raw:
                break
            line = raw.decode("ascii", errors="replace").strip()
            if not line or line.startswith("#"):
                continue
            key, _, val = line.partition(" ")
            hdr[key.upper()] = val.split()
            if key.upper() == "DATA":
                break
    if "DATA" not in hdr or "FIELDS" not in hdr:
        raise CloudIOError(f"{p}: not a PCD file (no FIELDS/DATA header)")
    fields = [s.lower() for s in hdr["FIELDS"]]
    if not all(k in fields for k in ("x", "y", "z")):
        raise CloudIOError(f"{p}: PCD has no x y z fields (fields: {' '.join(fields)})")
    fmt = hdr["DATA"][0].lower() if hdr["DATA"] else ""
    if fmt not in ("ascii", "binary", "binary_compressed"):
        raise CloudIOError(f"{p}: unsupported PCD DATA format {fmt!r}")
    try:
        w = int(hdr.get("WIDTH", ["0"])[0])
        h = int(hdr.get("HEIGHT", ["1"])[0])
        sizes = [int(v) for v in hdr.get("SIZE", ["4"] * len(fields))]
        counts = [int(v) for v in hdr.get("COUNT", ["1"] * len(fields))]
        points = int(hdr.get("POINTS", [str(w * h)])[0])
    except ValueError:
        raise CloudIOError(f"{p}: bad WIDTH/HEIGHT/SIZE/COUNT/POINTS in PCD header") from None
    types = [t.upper() for t in hdr.get("TYPE", ["F"] * len(fields))]
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise CloudIOError(f"{p}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    return {"fields": fields, "format": fmt, "width": w, "height": h, "sizes": sizes, "types": types,
            "counts": counts, "points": points}


_PCD_KINDS = {"F": "f", "I": "i", "U": "u"}


def _pcd_dtype(p: Path, hdr: dict) -> np.dtype:
    """The per-point record of a PCD file as a numpy structured dtype (little-endian)."""
    cols = []
    for i, (name, size, kind, count) in enumerate(zip(hdr["fields"], hdr["sizes"], hdr["types"], hdr["counts"])):
        if kind not in _PCD_KINDS or size not in (1, 2, 4, 8) or (kind == "F" and size not in (4, 8)):
            raise CloudIOError(f"{p}: unsupported PCD field {name!r} (TYPE {kind}, SIZE {size})")
        base = np.dtype(f"<{_PCD_KINDS[kind]}{size}")
        cols.append((f"{i}_{name}", base, (count,)) if count > 1 else (f"{i}_{name}", base))
    return np.dtype(cols)


def _lzf_decompress(data: bytes, out_len: int) -> bytes:
    """Decompress LZF (the codec of PCD binary_compressed)."""
    out = bytearray(out_len)
    i = o = 0
    n = len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            out[o:o + run] = data[i:i + run]
            i += run
            o += run
            continue
        length = ctrl >> 5
        if length == 7:
            length += data[i]
            i += 1
        ref = o - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0 or o + length > out_len:
            raise ValueError("corrupt LZF stream")
        if ref + length <= o:
            out[o:o + length] = out[ref:ref + length]
        else:
            for k in range(length):
                out[o + k] = out[ref + k]
        o += length
    if o != out_len:
        raise ValueError(f"LZF stream gave {o} bytes, header says {out_len}")
    return bytes(out)


def _read_pcd_numpy(p: Path, hdr: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """Read x y z (and normals when present) of any valid PCD v0.7 file with numpy.

    Used for files Open3D's reader mishandles (coordinates stored as doubles or integers)."""
    dt = _pcd_dtype(p, hdr)
    n = hdr["points"]
    raw = p.read_bytes()
    start = raw.find(b"\nDATA")
    start = raw.find(b"\n", start + 1) + 1 if start >= 0 else -1
    if start <= 0:
        raise CloudIOError(f"{p}: no DATA line")
    body = raw[start:]
    try:
        if hdr["format"] == "ascii":
            flat = [c for c, cnt in zip(hdr["fields"], hdr["counts"]) for _ in range(cnt)]
            table = np.loadtxt(body.decode("ascii", errors="replace").splitlines(), ndmin=2, dtype=np.float64)
            if table.shape[1] != len(flat):
                raise CloudIOError(f"{p}: ASCII rows have {table.shape[1]} values, header says {len(flat)}")
            col = {name: table[:, flat.index(name)] for name in set(flat) if flat.count(name) == 1}
        else:
            if hdr["format"] == "binary":
                if len(body) < n * dt.itemsize:
                    raise CloudIOError(f"{p}: binary data shorter than {n} points")
                rec = np.frombuffer(body, dtype=dt, count=n)
                col = {name.split("_", 1)[1]: rec[name].astype(np.float64) for name in dt.names
                       if rec[name].ndim == 1}
            else:
                if len(body) < 8:
                    raise CloudIOError(f"{p}: binary_compressed data too short")
                csize, usize = np.frombuffer(body[:8], dtype="<u4")
                if usize != n * dt.itemsize:
                    raise CloudIOError(f"{p}: compressed size header does not match {n} points")
                plain = _lzf_decompress(body[8:8 + int(csize)], int(usize))
                col, off = {}, 0
                for name in dt.names:
                    fdt = dt.fields[name][0]
                    arr = np.frombuffer(plain, dtype=fdt.base, count=n * max(1, int(np.prod(fdt.shape))), offset=off)
                    off += arr.nbytes
                    if not fdt.shape:
                        col[name.split("_", 1)[1]] = arr.astype(np.float64)
    except (ValueError, IndexError) as e:
        raise CloudIOError(f"{p}: unreadable PCD data ({e})") from None
    pts = np.stack([col["x"], col["y"], col["z"]], axis=1)
    normals = None
    if all(k in col for k in ("normal_x", "normal_y", "normal_z")):
        normals = np.stack([col["normal_x"], col["normal_y"], col["normal_z"]], axis=1)
    return pts, normals


def read_cloud(path, units: str = "auto") -> Cloud:
    """Read a point cloud (.pcd ascii/binary/binary_compressed, .ply, .xyz) into metres.

    NaN / infinite points are dropped (organized PCD keeps the grid shape and the index of each
    kept point). A mesh PLY gives its vertices. ``units``: "m", "mm" or "auto" (decided from the
    extents and logged at INFO on the ``cellctl.vision.io`` logger; also in ``Cloud.unit_reason``).
    Raises CloudIOError for a missing/unreadable/truncated/empty/all-NaN file."""
    o3d = _o3d()
    p = _check_path(path, CLOUD_SUFFIXES)
    check_file(p)
    organized = None
    if p.suffix.lower() == ".pcd":
        hdr = _pcd_header(p)
        if hdr["height"] > 1 and hdr["width"] > 1:
            organized = (hdr["height"], hdr["width"])
        xyz = [hdr["fields"].index(k) for k in ("x", "y", "z")]
        own_reader = any(hdr["types"][i] != "F" or hdr["sizes"][i] != 4 or hdr["counts"][i] != 1 for i in xyz)
    else:
        own_reader = False
    if own_reader:
        # Open3D reads only 4-byte float coordinates correctly (doubles come back as zeros).
        pts, normals = _read_pcd_numpy(p, hdr)
        colors = None
    else:
        try:
            with quiet_stdout():
                pcd = o3d.io.read_point_cloud(str(p), remove_nan_points=False, remove_infinite_points=False)
        except Exception as e:  # Open3D raises RuntimeError on some malformed files
            raise CloudIOError(f"{p}: unreadable ({e})") from None
        pts = np.asarray(pcd.points, dtype=np.float64)
        normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
        colors = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() else None
    if pts.size == 0:
        raise CloudIOError(f"{p}: no points could be read (empty or malformed file)")
    ok = np.isfinite(pts).all(axis=1)
    if not ok.any():
        raise CloudIOError(f"{p}: all {len(pts)} points are NaN/infinite")
    if normals is not None:
        normals = normals[ok]
        bad = ~np.isfinite(normals).all(axis=1)
        if bad.all():
            normals = None
        elif bad.any():
            normals[bad] = 0.0
    if colors is not None:
        colors = colors[ok]
    grid_index = np.flatnonzero(ok) if organized is not None and organized[0] * organized[1] == len(pts) else None
    if grid_index is None:
        organized = None
    pts = pts[ok]
    scale, unit, reason = decide_units(pts, units)
    if units == "auto":
        log.info("%s: %s", p.name, reason)
    return Cloud(points=pts * scale, normals=normals, colors=colors, scale=scale, unit=unit,
                 unit_reason=reason, organized_shape=organized, grid_index=grid_index, path=str(p))


def read_mesh(path, units: str = "auto"):
    """Read a triangle mesh (.ply / .stl / .obj ...) scaled to metres (``units`` as in read_cloud).

    Raises CloudIOError when the file is missing, unreadable or has no triangles. The "auto" unit
    decision is logged; ``read_model_info`` returns it."""
    mesh, _scale, _unit, _reason = _read_mesh(path, units)
    return mesh


def _read_mesh(path, units):
    o3d = _o3d()
    p = _check_path(path, MESH_SUFFIXES)
    check_file(p)
    try:
        with quiet_stdout():
            mesh = o3d.io.read_triangle_mesh(str(p))
    except Exception as e:
        raise CloudIOError(f"{p}: unreadable mesh ({e})") from None
    v = np.asarray(mesh.vertices)
    if len(mesh.triangles) == 0 or v.size == 0:
        raise CloudIOError(f"{p}: no triangles in mesh")
    if not np.isfinite(v).all():
        raise CloudIOError(f"{p}: mesh has NaN/infinite vertices")
    scale, unit, reason = decide_units(v, units)
    if units == "auto":
        log.info("%s: %s", p.name, reason)
    if scale != 1.0:
        mesh.scale(scale, center=np.zeros(3))
    return mesh, scale, unit, reason


def read_model(path, units: str = "auto"):
    """Read a model file: returns (cloud, mesh); exactly one is not None.

    .stl/.obj are meshes; a .ply is a mesh when it has triangles, else a cloud; .pcd is a cloud.
    ``read_model_info`` also returns the unit decision."""
    cloud, mesh, _info = read_model_info(path, units)
    return cloud, mesh


def read_model_info(path, units: str = "auto"):
    """Like ``read_model`` but also returns a dict {"scale", "unit", "unit_reason", "kind"}."""
    o3d = _o3d()
    p = Path(path)
    suf = p.suffix.lower()
    if suf in (".stl", ".obj", ".off", ".gltf", ".glb"):
        mesh, scale, unit, reason = _read_mesh(p, units)
        return None, mesh, {"scale": scale, "unit": unit, "unit_reason": reason, "kind": "mesh"}
    if suf == ".ply":
        _check_path(p, CLOUD_SUFFIXES)
        try:
            with quiet_stdout():
                mesh = o3d.io.read_triangle_mesh(str(p))
        except Exception:
            mesh = None
        if mesh is not None and len(mesh.triangles) > 0:
            mesh, scale, unit, reason = _read_mesh(p, units)
            return None, mesh, {"scale": scale, "unit": unit, "unit_reason": reason, "kind": "mesh"}
    cloud = read_cloud(p, units)
    return cloud, None, {"scale": cloud.scale, "unit": cloud.unit, "unit_reason": cloud.unit_reason,
                         "kind": "cloud"}


def write_cloud(path, points, normals=None, colors=None, *, ascii: bool = False) -> None:
    """Write points (metres) to .ply or .pcd (binary by default). Raises CloudIOError on failure."""
    o3d = _o3d()
    p = Path(path)
    if p.suffix.lower() not in (".ply", ".pcd"):
        raise CloudIOError(f"{p}: can only write .ply or .pcd")
    pcd = points if hasattr(points, "points") else to_o3d(points, normals, colors)
    if len(pcd.points) == 0:
        raise CloudIOError(f"{p}: refusing to write an empty cloud")
    with quiet_stdout():
        ok = o3d.io.write_point_cloud(str(p), pcd, write_ascii=ascii)
    if not ok:
        raise CloudIOError(f"{p}: could not write")
