"""cellctl capture: grab frames from a configured camera and save them in the capture layout.

Writes DIR/NNNNNN_depth.png (uint16 mm), NNNNNN_intensity.png / _color.png / _confidence.png,
NNNNNN.ply (points, metres, camera frame), DIR/intrinsics.json and, when the camera is calibrated
(a calibration entry with fixed_T_base_camera, or frames that carry T_base_camera), DIR/extrinsics.json.
Exit codes: 0 done, 2 bad config or arguments (nothing touched), 1 the camera failed.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

from cellctl.commands import fail

log = logging.getLogger("cellctl.capture")


def add_arguments(p):
    p.add_argument("--config", help="cell config YAML (embedded sim.yaml by default)")
    p.add_argument("--camera", required=True, help="camera name in the config's cameras section")
    p.add_argument("--out", required=True, help="output directory (created; must not already hold frames)")
    p.add_argument("--count", type=int, default=1, help="frames to capture (default 1)")
    p.add_argument("--timeout", type=float, help="seconds to wait for each frame (default: the camera's timeout)")
    p.add_argument("--no-ply", action="store_true", help="do not write the per-frame PLY")
    p.add_argument("--json", action="store_true", help="print one JSON summary object on stdout")


def _fail(msg: str, code: int, as_json: bool) -> int:
    return fail("capture", msg, code, as_json=as_json, ok=False)


def _calibrated_T(cfg, name: str):
    for c in cfg.calibration:
        if c.camera == name and c.fixed_T_base_camera is not None:
            return np.asarray(c.fixed_T_base_camera, dtype=float)
    return None


def _holds_frames(d: Path) -> bool:
    return d.exists() and any(f.name[:6].isdigit() or f.name in ("intrinsics.json", "extrinsics.json")
                              for f in d.iterdir())


def run(args) -> int:
    from cellctl.config import ConfigError, load_config
    from cellctl.errors import DeviceError

    as_json = bool(args.json)
    # ---- everything checked before the device is touched
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        for m in e.messages:
            print(m, file=sys.stderr)
        if as_json:
            print(json.dumps({"ok": False, "error": "; ".join(e.messages)}))
        return 2
    if args.camera not in cfg.cameras:
        known = ", ".join(sorted(cfg.cameras)) or "none"
        return _fail(f"no camera {args.camera!r} in the config (cameras: {known})", 2, as_json)
    if args.count < 1:
        return _fail(f"--count must be at least 1, got {args.count}", 2, as_json)
    if args.timeout is not None and args.timeout <= 0:
        return _fail(f"--timeout must be positive, got {args.timeout}", 2, as_json)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _fail(f"--out {out} exists and is not a directory", 2, as_json)
    if _holds_frames(out):
        return _fail(f"--out {out} already holds frames; give a new or empty directory", 2, as_json)
    cam_cfg = cfg.cameras[args.camera]
    try:
        from cellctl.drivers import make_camera
        if cam_cfg.type == "replay":  # relative paths are relative to the config file
            cam_cfg = cam_cfg.model_copy(update={"path": str(cfg.resolve(cam_cfg.path))})
        cam = make_camera(args.camera, cam_cfg)
    except (ImportError, ValueError) as e:
        return _fail(f"camera {args.camera!r} ({cam_cfg.type}): driver not available: {e}", 2, as_json)
    timeout = args.timeout if args.timeout is not None else getattr(cam_cfg, "timeout", 5.0)
    T_cfg = _calibrated_T(cfg, args.camera)

    # ---- the device
    from cellctl.frameio import FrameIOError, save_frame, write_extrinsics, write_intrinsics, frame_paths

    summary = {"ok": False, "camera": args.camera, "type": cam_cfg.type, "out": str(out), "frames": []}
    intr0 = None
    T_written = None
    try:
        cam.configure()
        cam.activate()
        out.mkdir(parents=True, exist_ok=True)
        for i in range(args.count):
            frame = cam.capture(timeout=timeout)
            written = save_frame(out, i, frame, ply=not args.no_ply)
            if frame.intrinsics is not None:
                if intr0 is None:
                    intr0 = frame.intrinsics
                    write_intrinsics(out / "intrinsics.json", intr0)
                elif frame.intrinsics != intr0:
                    p = frame_paths(out, i)["intrinsics"]
                    write_intrinsics(p, frame.intrinsics)
                    written["intrinsics"] = str(p)
            T = T_cfg if T_cfg is not None else frame.meta.get("T_base_camera")
            if T is not None and T_written is None:
                write_extrinsics(out / "extrinsics.json", T)
                T_written = np.asarray(T, float)
            summary["frames"].append({"index": i, "files": written, "points": int(len(frame.points)),
                                      "invalid_fraction": frame.meta.get("invalid_fraction"),
                                      "too_many_invalid": bool(frame.meta.get("too_many_invalid", False))})
            log.info("frame %d: %d points -> %s", i, len(frame.points), ", ".join(sorted(written)))
    except DeviceError as e:
        summary["error"] = str(e)
        print(f"cellctl capture: {e}", file=sys.stderr)
        if as_json:
            print(json.dumps(summary))
        return 1
    except (FrameIOError, OSError) as e:
        summary["error"] = f"writing frames: {e}"
        print(f"cellctl capture: writing frames: {e}", file=sys.stderr)
        if as_json:
            print(json.dumps(summary))
        return 1
    finally:
        for step in (cam.deactivate, cam.cleanup):
            try:
                step()
            except Exception as e:  # the frames are saved; a failing teardown is only logged
                log.warning("%s: %s", step.__name__, e)
        cam.shutdown()
    summary.update(ok=True, intrinsics=intr0.to_json() if intr0 is not None else None,
                   extrinsics=T_written is not None)
    if intr0 is None:
        log.warning("camera %s gave no intrinsics: no intrinsics.json written", args.camera)
    print(f"cellctl capture: {len(summary['frames'])} frame(s) from {args.camera} -> {out}", file=sys.stderr)
    if as_json:
        print(json.dumps(summary))
    return 0
