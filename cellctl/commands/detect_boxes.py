"""cellctl detect-boxes: boxes of a known size in a depth image (or a cloud) -> poses as JSON."""
from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("cellctl.detect_boxes")


class BadInput(ValueError):
    """Input that cannot be used (exit 2)."""


# box sizes are metres: a carton side above WARN_SIDE_M is unusual on a pallet, one above
# MAX_SIDE_M is no pallet load at all (millimetres or centimetres given by mistake)
WARN_SIDE_M = 1.5
MAX_SIDE_M = 3.0


def check_size_units(size) -> None:
    """Refuse (BadInput) a box size that is clearly not in metres; warn on stderr when it looks odd."""
    big = max(size)
    if big > MAX_SIDE_M:
        mm = " ".join(f"{v / 1000:g}" for v in size)
        raise BadInput(f"box size {' '.join(f'{v:g}' for v in size)} is not in metres (a side over "
                       f"{MAX_SIDE_M:g} m; if these are millimetres, use --box-size {mm})")
    if big > WARN_SIDE_M:
        print(f"cellctl detect-boxes: warning: box size {' '.join(f'{v:g}' for v in size)} has a side over "
              f"{WARN_SIDE_M:g} m; --box-size is in metres", file=sys.stderr)


def add_arguments(p):
    src = p.add_argument_group("input (either --depth + --intrinsics, or --cloud)")
    src.add_argument("--depth", metavar="DEPTH.png", help="16-bit PNG, millimetres along z, 0 = invalid")
    src.add_argument("--intrinsics", metavar="INTR.json", help='{"width","height","fx","fy","cx","cy"}')
    src.add_argument("--cloud", metavar="SCENE.ply|.pcd", help="point cloud (metres; camera frame unless --cam-to-base)")
    p.add_argument("--box-size", nargs=3, type=float, metavar=("L", "W", "H"), required=True,
                   help="box length, width, height in metres (L >= W)")
    p.add_argument("--color", metavar="COLOR.png", help="optional color/intensity image of the same size")
    p.add_argument("--cam-to-base", metavar="EXTR.json",
                   help='{"T_base_camera": 4x4 row-major} (also {"cam2root": 4x4}); poses then in the base frame')
    p.add_argument("--view", choices=("auto", "top", "front"), default="auto",
                   help="which faces to look for (front without --cam-to-base: up is taken from the floor and box tops seen)")
    p.add_argument("--no-support-check", action="store_true",
                   help="report boxes without checking that their height fits what they stand on (diagnostics)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _read_json(path, what):
    try:
        return json.loads(Path(path).read_text(encoding="utf-8-sig"))     # a BOM (Windows tools) is fine
    except OSError as e:
        raise BadInput(f"{what} {path}: cannot read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadInput(f"{what} {path}: not valid JSON ({e})") from None


def read_extrinsics(path) -> np.ndarray:
    """T_base_camera from {"T_base_camera": 4x4} or {"cam2root": 4x4} (p_base = T p_camera)."""
    from cellctl.geometry import T_from_json

    d = _read_json(path, "extrinsics")
    key = next((k for k in ("T_base_camera", "cam2root") if isinstance(d, dict) and k in d), None)
    if key is None:
        if isinstance(d, list):
            obj = d
        else:
            raise BadInput(f"extrinsics {path}: expected key 'T_base_camera' (or 'cam2root')")
    else:
        obj = d[key]
    try:
        return T_from_json(obj, rounded=True, where=f"extrinsics {path}")
    except (ValueError, TypeError) as e:
        raise BadInput(f"extrinsics {path}: {e}") from None


def read_depth_png(path) -> np.ndarray:
    """16-bit PNG in millimetres -> float32 metres (0 invalid)."""
    import cv2

    if not Path(path).is_file():
        raise BadInput(f"depth {path}: no such file")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadInput(f"depth {path}: unreadable image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise BadInput(f"depth {path}: expected a single-channel 16-bit PNG, got {img.dtype} shape {img.shape}")
    return img.astype(np.float32) / 1000.0


def read_intrinsics(path):
    from cellctl.frameio import FrameIOError, intrinsics_from_json

    d = _read_json(path, "intrinsics")
    try:
        return intrinsics_from_json(d, f"intrinsics {path}")
    except FrameIOError as e:
        raise BadInput(str(e)) from None


def run(args) -> int:
    try:
        return _run(args)
    except BadInput as e:
        print(f"cellctl detect-boxes: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import cv2

    from cellctl.vision.boxes import check_box_size, detect_boxes, detect_boxes_in_cloud

    try:
        size = check_box_size(args.box_size)
    except ValueError as e:
        raise BadInput(str(e)) from None
    check_size_units(size)
    if args.cloud and (args.depth or args.intrinsics):
        raise BadInput("give either --cloud or --depth with --intrinsics, not both")
    if not args.cloud and not (args.depth and args.intrinsics):
        raise BadInput("need --depth and --intrinsics (or --cloud)")
    T_bc = read_extrinsics(args.cam_to_base) if args.cam_to_base else None
    opts = {"view": args.view}
    if args.cloud:
        from cellctl.vision.io import CloudIOError, read_cloud

        try:
            cloud = read_cloud(args.cloud)
        except CloudIOError as e:
            raise BadInput(str(e)) from None
        t0 = time.perf_counter()
        organized = None
        if cloud.organized_shape is not None and cloud.grid_index is not None:
            organized = (*cloud.organized_shape, cloud.grid_index)
        image = {}
        dets = detect_boxes_in_cloud(cloud.points, size, T_base_cloud=T_bc, organized=organized,
                                     image_out=image, **opts)
        # a cloud seen from its own camera is checked on that camera's rays (a carton that rays
        # run through is no carton), as a depth image is; any other on its points
        scene = {"depth": image["depth"], "intr": image["intr"]} if image else {"points": cloud.points}
    else:
        depth = read_depth_png(args.depth)
        intr = read_intrinsics(args.intrinsics)
        if (intr.height, intr.width) != depth.shape:
            raise BadInput(f"intrinsics are {intr.width}x{intr.height} but {args.depth} is "
                           f"{depth.shape[1]}x{depth.shape[0]}")
        color = None
        if args.color:
            if not Path(args.color).is_file():
                raise BadInput(f"color {args.color}: no such file")
            color = cv2.imread(str(args.color), cv2.IMREAD_UNCHANGED)
            if color is None:
                raise BadInput(f"color {args.color}: unreadable image")
            if color.shape[:2] != depth.shape:
                raise BadInput(f"color {args.color} is {color.shape[1]}x{color.shape[0]}, depth is "
                               f"{depth.shape[1]}x{depth.shape[0]}")
            if color.ndim == 3 and color.shape[2] == 4:
                color = color[..., :3]
        t0 = time.perf_counter()
        dets = detect_boxes(depth, intr, size, T_base_camera=T_bc, color=color, **opts)
        scene = {"depth": depth, "intr": intr}
    if not args.no_support_check:
        from cellctl.vision.boxsupport import verify_support

        chk = verify_support(dets, **scene, T_base_camera=T_bc, box_size=size)
        for d, why in chk.rejected:
            log.warning("box at %s not reported: %s", np.round(d.T[:3, 3], 3).tolist(), why)
        dets = chk.kept
    dt = (time.perf_counter() - t0) * 1e3
    out = {"boxes": [d.to_json() for d in dets], "time_ms": round(dt, 2)}
    log.info("%d boxes in %.1f ms", len(dets), dt)
    if args.json:
        from cellctl.commands import emit_json

        emit_json(out)
    else:
        for d in dets:
            p = d.T[:3, 3]
            print(f"box at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m  score {d.score:.2f}  face {d.face}", file=sys.stdout)
        print(f"{len(dets)} boxes, {dt:.1f} ms")
    return 0
