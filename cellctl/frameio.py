"""Frames on disk: the directory layout `cellctl capture` writes and the replay camera reads.

Layout of a capture directory (one frame per index, zero-padded to 6 digits)::

    DIR/000000_depth.png       uint16 depth along z, millimetres, 0 = invalid
    DIR/000000_intensity.png   intensity (uint8 or uint16, as the camera gave it)
    DIR/000000_color.png       color (8-bit, stored BGR as PNG files are)
    DIR/000000_confidence.png  confidence (uint8 or uint16)
    DIR/000000.ply             the frame's valid points, metres, camera frame (binary PLY)
    DIR/intrinsics.json        {"width","height","fx","fy","cx","cy"[,"dist"]}
    DIR/extrinsics.json        {"T_base_camera": 4x4 row-major, metres}   (when calibrated)
    DIR/000000_intrinsics.json only when a frame's intrinsics differ from DIR/intrinsics.json

Each part is optional except that a frame has a depth PNG or a cloud (PLY/PCD).
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from cellctl.frame import Frame, Intrinsics

log = logging.getLogger(__name__)

DEPTH_PNG_MAX_M = 65.535
INDEX_DIGITS = 6
# file-name words that give a picture its role; other words form the frame key
ROLE_WORDS = {
    "depth": "depth", "range": "depth", "distance": "depth",
    "intensity": "intensity", "ir": "intensity", "gray": "intensity", "grey": "intensity", "amplitude": "intensity",
    "color": "color", "colour": "color", "rgb": "color",
    "confidence": "confidence", "conf": "confidence",
}
# words dropped from keys ("raw_depth.png" and "color_image.png" are the same frame)
NOISE_WORDS = {"raw", "image", "img", "frame", "map"}
CLOUD_SUFFIXES = (".ply", ".pcd")


class FrameIOError(ValueError):
    """A frame file or directory could not be read or written (missing, unreadable, bad content)."""


def _cv2():
    import cv2
    return cv2


# ---------------------------------------------------------------- pictures
def depth_to_png_mm(depth_m: np.ndarray) -> np.ndarray:
    """Float depth (metres, 0/NaN invalid) -> uint16 millimetres; beyond 65.535 m becomes 0 (invalid)."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= DEPTH_PNG_MAX_M)
    mm = np.zeros(d.shape, dtype=np.uint16)
    mm[ok] = np.clip(np.round(d[ok] * 1000.0), 0, 65535).astype(np.uint16)
    return mm


def write_png(path: Path, img: np.ndarray) -> None:
    """Write a uint8/uint16 single-channel or 3-channel (RGB) picture as PNG."""
    a = np.asarray(img)
    if a.dtype not in (np.uint8, np.uint16):
        raise FrameIOError(f"{path}: PNG needs uint8 or uint16 pixels, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[..., ::-1]
    elif a.ndim != 2:
        raise FrameIOError(f"{path}: PNG needs H x W or H x W x 3 pixels, got shape {a.shape}")
    if not _cv2().imwrite(str(path), np.ascontiguousarray(a)):
        raise FrameIOError(f"{path}: could not write")


def read_png(path: Path) -> np.ndarray:
    """Read a PNG as stored (uint8/uint16; 3-channel pictures returned as RGB, alpha dropped)."""
    cv2 = _cv2()
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise FrameIOError(f"{path}: not a readable picture")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB if a.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return a


def read_depth_png(path: Path, scale_m: float = 0.001) -> np.ndarray:
    """uint16 depth PNG -> float32 metres (0 stays invalid). ``scale_m``: metres per PNG unit."""
    a = read_png(path)
    if a.ndim != 2 or a.dtype != np.uint16:
        raise FrameIOError(f"{path}: a depth PNG must be single-channel uint16, got {a.dtype} {a.shape}")
    return (a.astype(np.float32) * np.float32(scale_m)).astype(np.float32)


def to_storable(img: np.ndarray) -> np.ndarray:
    """Intensity/confidence as PNG pixels: integers kept; floats in [0, 1] -> uint16 0..65535."""
    a = np.asarray(img)
    if a.dtype in (np.uint8, np.uint16):
        return a
    if np.issubdtype(a.dtype, np.integer):
        return np.clip(a, 0, 65535).astype(np.uint16)
    f = np.nan_to_num(a.astype(np.float64), nan=0.0)
    hi = float(f.max()) if f.size else 0.0
    if hi > 1.0:
        return np.clip(np.round(f), 0, 65535).astype(np.uint16)
    return np.round(np.clip(f, 0.0, 1.0) * 65535).astype(np.uint16)


# ---------------------------------------------------------------- JSON side files
def write_intrinsics(path: Path, intr: Intrinsics) -> None:
    Path(path).write_text(json.dumps(intr.to_json(), indent=2) + "\n")


def read_intrinsics(path: Path) -> Intrinsics:
    """Read {"width","height","fx","fy","cx","cy"[,"dist"]}; FrameIOError when missing or bad."""
    try:
        return Intrinsics.from_json(json.loads(Path(path).read_text()))
    except FileNotFoundError:
        raise FrameIOError(f"{path}: no such file") from None
    except (ValueError, TypeError, AttributeError) as e:
        raise FrameIOError(f"{path}: bad intrinsics: {e}") from None


def write_extrinsics(path: Path, T_base_camera: np.ndarray) -> None:
    T = np.asarray(T_base_camera, dtype=float)
    Path(path).write_text(json.dumps({"T_base_camera": T.tolist()}, indent=2) + "\n")


def read_extrinsics(path: Path, key: str = "T_base_camera") -> np.ndarray:
    """Read a 4x4 rigid transform stored under ``key`` (row-major)."""
    from cellctl.geometry import T_from_json
    try:
        d = json.loads(Path(path).read_text())
        if not isinstance(d, dict) or key not in d:
            raise ValueError(f"no key {key!r}")
        return np.asarray(T_from_json(d[key], rounded=True, where=str(path)), dtype=float)
    except FileNotFoundError:
        raise FrameIOError(f"{path}: no such file") from None
    except (ValueError, TypeError) as e:
        raise FrameIOError(f"{path}: bad extrinsics: {e}") from None


# ---------------------------------------------------------------- whole frames
def frame_paths(out_dir: Path, index: int) -> dict[str, Path]:
    """Paths of frame ``index`` in the capture layout (keys depth, intensity, color, confidence, cloud)."""
    stem = f"{index:0{INDEX_DIGITS}d}"
    d = Path(out_dir)
    return {"depth": d / f"{stem}_depth.png", "intensity": d / f"{stem}_intensity.png",
            "color": d / f"{stem}_color.png", "confidence": d / f"{stem}_confidence.png",
            "cloud": d / f"{stem}.ply", "intrinsics": d / f"{stem}_intrinsics.json"}


def save_frame(out_dir: Path, index: int, frame: Frame, *, ply: bool = True) -> dict[str, str]:
    """Write one frame's parts in the capture layout; returns {part: path} of what was written.

    Depth is stored as uint16 mm (depth beyond 65.535 m becomes invalid). The PLY holds the
    frame's valid points (skipped when there are none)."""
    from cellctl.vision.io import write_cloud

    paths = frame_paths(out_dir, index)
    written: dict[str, str] = {}
    if frame.depth is not None:
        write_png(paths["depth"], depth_to_png_mm(frame.depth))
        written["depth"] = str(paths["depth"])
    for part in ("intensity", "confidence"):
        img = getattr(frame, part)
        if img is not None:
            write_png(paths[part], to_storable(img))
            written[part] = str(paths[part])
    if frame.color is not None:
        c = np.asarray(frame.color)
        if c.ndim == 3 and c.shape[2] == 4:
            c = c[..., :3]
        write_png(paths["color"], c if c.dtype in (np.uint8, np.uint16) else to_storable(c))
        written["color"] = str(paths["color"])
    pts = np.asarray(frame.points, dtype=np.float32).reshape(-1, 3)
    if ply and len(pts):
        write_cloud(paths["cloud"], pts)
        written["cloud"] = str(paths["cloud"])
    if not written:
        raise FrameIOError(f"frame {index}: nothing to write (no depth, pictures or points)")
    return written


def _role_and_key(name: str) -> tuple[str | None, str]:
    """'000003_depth.png' -> ('depth', '000003'); 'raw_depth.png' -> ('depth', ''); masks -> (None, ...)."""
    stem = name.rsplit(".", 1)[0]
    words = [w for w in re.split(r"[_\-. ]+", stem) if w]
    role = None
    rest = []
    for w in words:
        r = ROLE_WORDS.get(w.lower())
        if r is not None and role is None:
            role = r
        elif w.lower() not in NOISE_WORDS:
            rest.append(w)
    return role, "_".join(rest)


def scan_directory(path: Path) -> list[dict[str, Path]]:
    """Group the frame files of a directory into frames, in name order of their keys.

    PNGs are sorted into depth / intensity / color / confidence by the words of their names
    (``*_depth.png``, ``raw_depth.png``, ``color_image.png`` ...); files sharing the rest of the name
    form one frame. When a directory has depth PNGs, clouds (PLY/PCD) join the frame of the same
    key and other clouds are ignored; without depth PNGs each cloud is a frame. A directory of
    unnamed uint16 PNGs is read as depth frames."""
    d = Path(path)
    if not d.is_dir():
        raise FrameIOError(f"{d}: not a directory")
    frames: dict[str, dict[str, Path]] = {}
    clouds: dict[str, Path] = {}
    untagged: list[Path] = []
    for f in sorted(d.iterdir()):
        if not f.is_file():
            continue
        suf = f.suffix.lower()
        if suf in CLOUD_SUFFIXES:
            clouds.setdefault(_role_and_key(f.name)[1], f)
        elif suf == ".png":
            role, key = _role_and_key(f.name)
            if role is None:
                untagged.append(f)
            else:
                frames.setdefault(key, {}).setdefault(role, f)
    if not any("depth" in parts for parts in frames.values()) and untagged:
        for f in untagged:
            a = _cv2().imread(str(f), _cv2().IMREAD_UNCHANGED)
            if a is not None and a.ndim == 2 and a.dtype == np.uint16:
                frames.setdefault(_role_and_key(f.name)[1], {})["depth"] = f
    has_depth = any("depth" in parts for parts in frames.values())
    if has_depth:
        for key, f in clouds.items():
            if key in frames and "depth" in frames[key]:
                frames[key]["cloud"] = f
        out = [dict(parts, key=key) for key, parts in frames.items() if "depth" in parts]
    else:
        for key, f in clouds.items():
            frames.setdefault(key, {})["cloud"] = f
        out = [dict(parts, key=key) for key, parts in frames.items() if "cloud" in parts]
    out.sort(key=lambda p: str(p["key"]))
    for p in out:
        ij = d / f"{p['key']}_intrinsics.json"
        if p["key"] and ij.exists():
            p["intrinsics"] = ij
    return out


def fit_pinhole(xyz: np.ndarray, max_rms_px: float = 1.0) -> Intrinsics | None:
    """Pinhole intrinsics of an organized cloud (H x W x 3, metres, invalid NaN or z <= 0), by least
    squares on u = fx x/z + cx, v = fy y/z + cy; None when the grid is not a pinhole projection
    (RMS residual above ``max_rms_px``) or has too few valid points."""
    h, w = xyz.shape[:2]
    z = xyz[..., 2]
    ok = np.isfinite(xyz).all(axis=-1) & (z > 0)
    if ok.sum() < 10:
        return None
    if np.ptp(z[ok]) < 0.01 * float(np.median(z[ok])):
        return None     # one fronto-parallel plane: a scaled orthographic grid fits any focal length
    v, u = np.nonzero(ok)
    a = xyz[..., 0][ok] / z[ok]
    b = xyz[..., 1][ok] / z[ok]
    out = []
    for t, px in ((a, u), (b, v)):
        if np.ptp(t) < 1e-9:
            return None
        A = np.stack([t, np.ones_like(t)], axis=1)
        sol, *_ = np.linalg.lstsq(A, px.astype(np.float64), rcond=None)
        rms = float(np.sqrt(np.mean((A @ sol - px) ** 2)))
        if rms > max_rms_px or sol[0] <= 0:
            return None
        out.append(sol)
    (fx, cx), (fy, cy) = out
    return Intrinsics(w, h, float(fx), float(fy), float(cx), float(cy))


# ---------------------------------------------------------------- input checks
_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_HEADER_MAX = 1 << 16


def _data_lines(data: bytes) -> int:
    """Lines holding something in an ASCII body (blank lines at the end not counted)."""
    body = data.rstrip()
    return body.count(b"\n") + 1 if body else 0


def _check_ply(p: Path, size: int) -> None:
    with open(p, "rb") as f:
        head = f.read(_HEADER_MAX)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return                              # not a PLY header the check understands: the reader decides
    nl = head.find(b"\n", end)
    start = (nl + 1) if nl >= 0 else len(head)
    fmt, elements = None, []                # elements: [name, count, row bytes (lists counted empty), has list]
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) >= 3:
            try:
                elements.append([w[1], int(w[2]), 0, False])
            except ValueError:
                raise FrameIOError(f"{p}: PLY header: bad element count {w[2]!r}") from None
        elif w[0] == "property" and elements:
            if len(w) >= 5 and w[1] == "list":
                elements[-1][2] += _PLY_SIZES.get(w[2], 0)
                elements[-1][3] = True
            elif len(w) >= 3:
                elements[-1][2] += _PLY_SIZES.get(w[1], 0)
    if any(n < 0 for _, n, _, _ in elements):
        raise FrameIOError(f"{p}: PLY header: negative element count")
    nv = next((n for name, n, _, _ in elements if name == "vertex"), None)
    if fmt == "ascii":
        with open(p, "rb") as f:
            f.seek(start)
            lines = _data_lines(f.read())
        need = sum(n for _, n, _, _ in elements)
        if lines < need:
            raise FrameIOError(f"{p}: truncated PLY: the header declares {need} data lines "
                               f"({nv} vertices), the file has {lines}")
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        need = sum(n * row for _, n, row, _ in elements)    # a lower bound when lists are present
        if size - start < need:
            raise FrameIOError(f"{p}: truncated PLY: the header declares {nv} vertices "
                               f"(at least {need} data bytes), the file has {size - start}")


def _check_pcd(p: Path, size: int) -> None:
    with open(p, "rb") as f:
        head = f.read(_HEADER_MAX)
    fields: dict[str, list[str]] = {}
    pos = 0
    data_mode = None
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            return
        w = head[pos:nl].decode("ascii", errors="replace").split()
        pos = nl + 1
        if not w or w[0].startswith("#"):
            continue
        fields[w[0].upper()] = w[1:]
        if w[0].upper() == "DATA":
            data_mode = (w[1].lower() if len(w) > 1 else "")
            break
    if data_mode is None:
        return                              # no complete header: the reader reports it
    try:
        width = int(fields["WIDTH"][0])
        height = int(fields.get("HEIGHT", ["1"])[0])
        points = int(fields["POINTS"][0]) if "POINTS" in fields else width * height
        sizes = [int(v) for v in fields.get("SIZE", [])]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    except (KeyError, IndexError, ValueError):
        raise FrameIOError(f"{p}: PCD header: WIDTH, HEIGHT, POINTS, SIZE and COUNT must be integers") from None
    if width < 0 or height < 0 or points < 0:
        raise FrameIOError(f"{p}: PCD header: negative WIDTH, HEIGHT or POINTS")
    if width * height != points:
        raise FrameIOError(f"{p}: PCD header: WIDTH x HEIGHT = {width} x {height} is not POINTS {points}")
    row = sum(s * c for s, c in zip(sizes, counts))
    if data_mode == "ascii":
        with open(p, "rb") as f:
            f.seek(pos)
            lines = _data_lines(f.read())
        if lines < points:
            raise FrameIOError(f"{p}: truncated PCD: the header declares {points} points, the file has {lines} lines")
    elif data_mode == "binary":
        if size - pos < points * row:
            raise FrameIOError(f"{p}: truncated PCD: the header declares {points} points ({points * row} bytes), "
                               f"the file has {size - pos}")
    elif data_mode == "binary_compressed":
        with open(p, "rb") as f:
            f.seek(pos)
            sz = f.read(8)
        if len(sz) < 8:
            raise FrameIOError(f"{p}: truncated PCD: no compressed block")
        comp = int(np.frombuffer(sz[:4], "<u4")[0])
        if size - pos - 8 < comp:
            raise FrameIOError(f"{p}: truncated PCD: the compressed block is {comp} bytes, "
                               f"the file has {size - pos - 8}")


def check_cloud_file(path) -> None:
    """Refuse (FrameIOError) a PLY or PCD file whose body is shorter than its header declares, or a
    PCD whose WIDTH x HEIGHT is not its POINTS. Other files, and headers this check does not
    understand, are left to the reader."""
    p = Path(path)
    try:
        if not p.is_file():
            return
        size = p.stat().st_size
        suf = p.suffix.lower()
        if suf == ".ply":
            _check_ply(p, size)
        elif suf == ".pcd":
            _check_pcd(p, size)
    except OSError as e:
        raise FrameIOError(f"{p}: cannot read ({e.strerror or e})") from None


def check_intrinsics(intr: Intrinsics, where: str = "intrinsics") -> Intrinsics:
    """``Intrinsics.check`` with FrameIOError naming ``where``."""
    try:
        return intr.check()
    except ValueError as e:
        raise FrameIOError(f"{where}: {e}") from None


def intrinsics_from_json(d, where: str = "intrinsics") -> Intrinsics:
    """``Intrinsics.from_json`` (strict) with FrameIOError naming ``where``."""
    if not isinstance(d, dict):
        raise FrameIOError(f"{where}: expected a JSON object")
    try:
        return Intrinsics.from_json(d)
    except (ValueError, TypeError) as e:
        raise FrameIOError(f"{where}: {e}") from None
