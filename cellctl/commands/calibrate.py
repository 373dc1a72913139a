"""cellctl calibrate plan|collect|handeye|verify: hand-eye calibration from the command line."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("cellctl.calibrate")


def _pose_arg(s: str) -> np.ndarray:
    """'x,y,z,rx,ry,rz' (m, rotation vector rad) or a JSON 4x4 / a file holding one -> 4x4."""
    from cellctl.geometry import T_from_json, ur_pose_to_T
    p = Path(s)
    if p.exists():
        s = p.read_text()
    s = s.strip()
    if s.startswith("["):
        return T_from_json(json.loads(s), rounded=True, where="pose")
    v = [float(x) for x in s.split(",")]
    if len(v) != 6:
        raise ValueError("pose must be x,y,z,rx,ry,rz (m, rad) or a 4x4 JSON")
    return ur_pose_to_T(v)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="calib_cmd", metavar="STEP")

    h = sub.add_parser("handeye", help="solve hand-eye from a dataset directory")
    h.add_argument("--dataset", required=True, help="dataset directory (board.yaml + samples/, or franka layout)")
    h.add_argument("--mode", required=True, choices=["eye-in-hand", "eye-to-hand"],
                   help="eye-in-hand: camera on the tool (gives T_tool_camera); eye-to-hand: camera fixed in the "
                        "cell (gives T_base_camera)")
    h.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    h.add_argument("--output", help="write the result YAML (for the daemon) here")
    h.add_argument("--camera-serial", help="camera serial stored with the result")
    h.add_argument("--robot", help="robot name/model stored with the result")
    h.add_argument("--robot-sigma-mm", type=float, default=0.1, help="robot pose accuracy, mm (1 sigma)")
    h.add_argument("--robot-sigma-deg", type=float, default=0.01, help="robot rotation accuracy, deg (1 sigma)")
    h.add_argument("--refine-intrinsics", choices=["auto", "yes", "no"], default="auto",
                   help="refine the intrinsics jointly (auto: only when calibrated from the images)")
    h.add_argument("--bootstrap", type=int, default=0, help="bootstrap resamplings for the uncertainty (0 = off)")
    h.add_argument("--min-corners", type=int, default=6,
                   help="reject a sample with fewer board corners found (default 6)")
    h.add_argument("--max-reprojection-px", type=float, default=1.5,
                   help="reject a sample whose board pose reprojects worse than this, px rms (default 1.5)")
    h.add_argument("--max-edge-width-px", type=float, default=5.0, help="motion-blur limit (edge width, px)")
    h.add_argument("--max-view-angle-deg", type=float, default=70.0, help="edge-on limit")
    h.add_argument("--max-residual-deg", type=float, default=2.0,
                   help="no credible result (exit 3) above this rotation residual rms, deg")
    h.add_argument("--max-residual-mm", type=float, default=10.0,
                   help="no credible result (exit 3) above this translation residual rms, mm")
    h.add_argument("--max-residual-px-ratio", type=float, default=20.0,
                   help="no credible result (exit 3) when the reprojection rms exceeds this many times the "
                        "median PnP reprojection error (at least 0.1 px) plus 3 sigma of the robot accuracy in px")
    h.add_argument("--warn-uncertainty-deg", type=float, default=0.05,
                   help="warn (stderr and \"warnings\" in the JSON) when the 1-sigma rotation uncertainty exceeds this, deg")
    h.add_argument("--warn-uncertainty-mm", type=float, default=0.5,
                   help="warn when the 1-sigma translation uncertainty exceeds this, mm")

    pl = sub.add_parser("plan", help="plan robot poses around the board")
    pl.add_argument("--mode", required=True, choices=["eye-in-hand", "eye-to-hand"],
                    help="camera on the tool (eye-in-hand) or fixed in the cell (eye-to-hand)")
    pl.add_argument("--config", help="cell config for the workspace limits (embedded sim.yaml by default)")
    pl.add_argument("--count", type=int, default=15, help="number of poses (default 15, at least 3)")
    pl.add_argument("--board", help="board.yaml (for the board centre)")
    pl.add_argument("--board-pose", help="eye-in-hand: approximate T_base_target (x,y,z,rx,ry,rz or 4x4 JSON)")
    pl.add_argument("--camera-mount", help="eye-in-hand: approximate T_tool_camera")
    pl.add_argument("--camera-pose", help="eye-to-hand: approximate T_base_camera")
    pl.add_argument("--board-mount", help="eye-to-hand: approximate T_tool_target")
    pl.add_argument("--distance", type=float, nargs=2, default=[0.35, 0.6], metavar=("MIN", "MAX"), help="m")
    pl.add_argument("--max-tilt-deg", type=float, default=35.0,
                    help="largest tilt of the view axis from the board normal, deg (default 35)")
    pl.add_argument("--seed", type=int, default=0, help="random seed of the pose choice")
    pl.add_argument("--output", help="write the poses JSON here (also printed with --json)")
    pl.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    c = sub.add_parser("collect", help="move through planned poses and capture board images")
    c.add_argument("--config", help="cell config (embedded sim.yaml by default)")
    c.add_argument("--camera", help="camera name in the config (the only/first one by default)")
    c.add_argument("--poses", required=True, help="poses JSON from 'calibrate plan'")
    c.add_argument("--board", required=True, help="board.yaml")
    c.add_argument("--out", required=True, help="dataset directory to write")
    c.add_argument("--speed", type=float, default=0.1, help="m/s")
    c.add_argument("--settle", type=float, default=0.3, help="s to wait before capturing")
    c.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    v = sub.add_parser("verify", help="compare a calibration's predictions with observed board poses")
    v.add_argument("--calibration", required=True, help="result YAML from 'calibrate handeye --output'")
    v.add_argument("--dataset", help="dataset of new poses (offline check)")
    v.add_argument("--config", help="cell config: move and capture online (with --poses)")
    v.add_argument("--camera", help="camera name in the config (the only/first one by default)")
    v.add_argument("--poses", help="poses JSON for the online check")
    v.add_argument("--board", help="board.yaml for the online check")
    v.add_argument("--out", help="where the online check writes its images (a temp dir by default)")
    v.add_argument("--max-translation-mm", type=float, default=2.0, help="fail (exit 3) above this rms")
    v.add_argument("--max-rotation-deg", type=float, default=0.5, help="fail (exit 3) above this rms")
    v.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _emit(obj: dict, as_json: bool, text: str) -> None:
    if as_json:
        from cellctl.commands import emit_json

        emit_json(obj)
    else:
        print(text)


def _one_line(e) -> str:
    """A message on one line (YAML parser errors span several, with a caret drawing)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip() and set(ln.strip()) != {"^"}]
    return "; ".join(lines)


def _bad_handeye_options(args) -> str | None:
    """Why the numeric options of `calibrate handeye` cannot be used, or None."""
    import math

    if args.min_corners < 4:
        return "--min-corners must be at least 4 (a board pose needs 4 corners)"
    if args.bootstrap < 0:
        return "--bootstrap must be >= 0"
    for name in ("robot_sigma_mm", "robot_sigma_deg"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            return f"--{name.replace('_', '-')} must be a finite number >= 0"
    for name in ("max_reprojection_px", "max_edge_width_px", "max_view_angle_deg", "max_residual_deg",
                 "max_residual_mm", "max_residual_px_ratio", "warn_uncertainty_deg", "warn_uncertainty_mm"):
        v = getattr(args, name)
        if not v > 0:                    # NaN too; inf is a valid "no limit"
            return f"--{name.replace('_', '-')} must be > 0"
    return None


def run(args) -> int:
    cmd = getattr(args, "calib_cmd", None)
    if cmd is None:
        print("cellctl calibrate: give a step: plan, collect, handeye, verify", file=sys.stderr)
        return 2
    return {"handeye": _handeye, "plan": _plan, "collect": _collect, "verify": _verify}[cmd](args)


# ---------------------------------------------------------------- handeye
def _reference(ds, he) -> dict | None:
    """Comparison with a reference result shipped with the dataset (franka layout)."""
    ref = ds.meta.get("author_result")
    if not ref:
        return None
    from cellctl.calibration.synthetic import transform_error
    try:
        A = np.asarray(json.loads(Path(ref).read_text())["T_cam_gripper"], float)
    except (OSError, KeyError, ValueError):
        return None
    rot, tr = transform_error(he.X, A)
    return {"source": ref, "T_tool_camera": A.tolist(), "rotation_deg": rot, "translation_mm": tr,
            "note": "the author's cv2.calibrateHandEye (Daniilidis) result: a reference, not ground truth"}


def _uncertainty_warnings(u: dict, max_deg: float, max_mm: float, *, intrinsics_given: bool) -> list[str]:
    """Warnings for a solution whose own 1-sigma uncertainty is above what a pick needs: the data
    (views, their spread, the intrinsics) do not pin the transform down, however small the residuals."""
    out = []
    rot, tr = u["rotation_deg_total"], u["translation_mm_total"]
    if rot > max_deg or tr > max_mm:
        advice = "add views that tilt the board more and cover the image corners"
        if not intrinsics_given:
            advice += ", or give intrinsics.json from a separate intrinsic calibration"
        out.append(f"uncertainty {rot:.3f} deg / {tr:.2f} mm (1 sigma) exceeds {max_deg:g} deg / {max_mm:g} mm: "
                   f"{advice}")
    return out


def _handeye(args) -> int:
    from cellctl.calibration.dataset import DatasetError, load_dataset
    from cellctl.calibration.handeye import CalibrationFailed, CredibilityLimits, calibrate_handeye
    from cellctl.calibration.store import result_from_handeye, save_calibration
    from cellctl.calibration.targets import QualityLimits, TargetError

    from cellctl.commands import check_writable
    from cellctl.frameio import FrameIOError, check_intrinsics

    bad = _bad_handeye_options(args)
    if bad is None and args.output:
        bad = check_writable(args.output)
        bad = f"--output {bad}" if bad else None
    if bad:
        print(f"cellctl calibrate handeye: {bad}", file=sys.stderr)
        return 2
    try:
        ds = load_dataset(args.dataset)
        if ds.intrinsics is not None:
            check_intrinsics(ds.intrinsics, f"{Path(args.dataset) / 'intrinsics.json'}")
    except (DatasetError, TargetError, FrameIOError) as e:
        print(f"cellctl calibrate handeye: {_one_line(e)}", file=sys.stderr)
        return 2
    limits = QualityLimits(args.min_corners, args.max_reprojection_px, args.max_edge_width_px, args.max_view_angle_deg)
    refine = {"auto": None, "yes": True, "no": False}[args.refine_intrinsics]
    try:
        he = calibrate_handeye(ds, args.mode, limits=limits, refine_intrinsics=refine, bootstrap=args.bootstrap,
                               robot_sigma_mm=args.robot_sigma_mm, robot_sigma_deg=args.robot_sigma_deg,
                               credibility=CredibilityLimits(args.max_residual_deg, args.max_residual_mm,
                                                             args.max_residual_px_ratio))
    except CalibrationFailed as e:
        print(f"cellctl calibrate handeye: {e}", file=sys.stderr)
        if args.json:
            print(json.dumps({"error": str(e)}))
        return 3
    except (DatasetError, TargetError, ValueError) as e:
        print(f"cellctl calibrate handeye: {e}", file=sys.stderr)
        return 2
    out = he.to_json()
    warnings = _uncertainty_warnings(he.uncertainty, args.warn_uncertainty_deg, args.warn_uncertainty_mm,
                                     intrinsics_given=ds.intrinsics is not None)
    for w in warnings:
        log.warning("%s", w)
    out["warnings"] = warnings
    ref = _reference(ds, he)
    if ref:
        out["reference"] = ref
        log.warning("vs the author's result: %.3f deg, %.2f mm", ref["rotation_deg"], ref["translation_mm"])
    if args.output:
        try:
            p = save_calibration(result_from_handeye(he, camera_serial=args.camera_serial, robot=args.robot),
                                 args.output)
        except OSError as e:
            print(f"cellctl calibrate handeye: cannot write {args.output}: {e.strerror or e}", file=sys.stderr)
            return 2
        out["output"] = str(p)
    xn = "T_tool_camera" if args.mode == "eye-in-hand" else "T_base_camera"
    lines = [f"{xn} ({he.method}, {he.samples_used} samples):"]
    lines += ["  " + " ".join(f"{v:+.6f}" for v in row) for row in he.X]
    r, u = he.residuals, he.uncertainty
    lines.append(f"residuals: {r['rotation_deg_rms']:.3f} deg, {r['translation_mm_rms']:.2f} mm, "
                 f"{r['reprojection_px_rms']:.3f} px rms")
    lines.append(f"uncertainty (1 sigma): {u['rotation_deg_total']:.3f} deg, {u['translation_mm_total']:.2f} mm")
    lines.append("per method (pose residual rms):")
    for k, m in he.per_method.items():
        lines.append(f"  {k:12s} {m['residuals']['rotation_deg_rms']:.3f} deg {m['residuals']['translation_mm_rms']:.2f} mm"
                     f" {m['residuals']['reprojection_px_rms']:.3f} px")
    for rj in he.rejected:
        lines.append(f"rejected {rj['sample']}: {', '.join(rj['reasons'])}")
    if ref:
        lines.append(f"vs reference: {ref['rotation_deg']:.3f} deg, {ref['translation_mm']:.2f} mm")
    _emit(out, args.json, "\n".join(lines))
    return 0


# ---------------------------------------------------------------- plan
def _load_cfg(path):
    from cellctl.config import ConfigError, load_config
    try:
        return load_config(path)
    except ConfigError as e:
        print(f"cellctl calibrate: {e}", file=sys.stderr)
        return None


def _plan(args) -> int:
    from cellctl.calibration.plan import PlanLimits, plan_poses, rotation_diversity
    from cellctl.calibration.targets import TargetError, load_board
    from cellctl.geometry import T_to_json

    import math

    from cellctl.commands import check_writable

    lo, hi = args.distance
    bad = None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        bad = "--distance MIN MAX needs 0 < MIN <= MAX (metres)"
    elif not 0 < args.max_tilt_deg < 90:          # NaN too
        bad = "--max-tilt-deg must be within 0..90"
    elif args.output and check_writable(args.output):
        bad = f"--output {check_writable(args.output)}"
    if bad:
        print(f"cellctl calibrate plan: {bad}", file=sys.stderr)
        return 2
    cfg = _load_cfg(args.config)
    if cfg is None:
        return 2
    try:
        center = load_board(args.board).center() if args.board else np.zeros(3)
        kw = {}
        for name, attr in (("T_base_target", "board_pose"), ("T_tool_camera", "camera_mount"),
                           ("T_base_camera", "camera_pose"), ("T_tool_target", "board_mount")):
            if getattr(args, attr):
                kw[name] = _pose_arg(getattr(args, attr))
        if args.count < 3:
            raise ValueError("--count must be at least 3")
        poses = plan_poses(args.count, args.mode, board_center=center, limits=PlanLimits.from_workspace(cfg.workspace),
                           distance=tuple(args.distance), max_tilt_deg=args.max_tilt_deg, seed=args.seed, **kw)
    except (TargetError, ValueError, OSError) as e:
        print(f"cellctl calibrate plan: {e}", file=sys.stderr)
        return 2
    out = {"mode": args.mode, "poses": [T_to_json(T) for T in poses], "diversity": rotation_diversity(poses)}
    if args.output:
        try:
            Path(args.output).write_text(json.dumps(out, indent=1))
        except OSError as e:
            print(f"cellctl calibrate plan: cannot write {args.output}: {e.strerror or e}", file=sys.stderr)
            return 2
    d = out["diversity"]
    _emit(out, args.json, f"{len(poses)} poses; rotation-axis spread {', '.join(f'{s:.1f}' for s in d['axis_spread_deg'])} deg"
          + (f"; written to {args.output}" if args.output else ""))
    return 0


# ---------------------------------------------------------------- collect / verify online
def _read_poses(path) -> list[np.ndarray]:
    from cellctl.geometry import T_from_json
    d = json.loads(Path(path).read_text())
    poses = d["poses"] if isinstance(d, dict) else d
    if not poses:
        raise ValueError("no poses in the file")
    return [T_from_json(T, rounded=True, where=f"{path} pose {i}") for i, T in enumerate(poses)]


def _drivers(cfg, camera_name):
    from cellctl.drivers import make_camera, make_robot
    if cfg.robot is None:
        raise ValueError("the config has no robot")
    if not cfg.cameras:
        raise ValueError("the config has no camera")
    name = camera_name or next(iter(cfg.cameras))
    if name not in cfg.cameras:
        raise ValueError(f"unknown camera {name!r}; cameras: {sorted(cfg.cameras)}")
    return make_robot("robot", cfg.robot), make_camera(name, cfg.cameras[name]), name


def _run_collect(cfg, camera_name, poses, board, out, speed, settle) -> list[str]:
    from cellctl.calibration.collect import collect
    robot, camera, _name = _drivers(cfg, camera_name)
    try:
        robot.configure()
        camera.configure()
        robot.activate()
        camera.activate()
        return collect(robot, camera, poses, out, board, speed=speed, settle=settle)
    finally:
        for d in (camera, robot):
            d.shutdown()


def _collect(args) -> int:
    from cellctl.calibration.targets import TargetError, load_board
    from cellctl.commands import check_writable
    from cellctl.errors import DeviceError

    cfg = _load_cfg(args.config)
    if cfg is None:
        return 2
    try:
        board = load_board(args.board)
        poses = _read_poses(args.poses)
        _drivers(cfg, args.camera)   # checks names before anything moves
    except OSError as e:
        print(f"cellctl calibrate collect: cannot read {getattr(e, 'filename', None) or args.poses}: "
              f"{e.strerror or e}", file=sys.stderr)
        return 2
    except (TargetError, ValueError, KeyError) as e:
        print(f"cellctl calibrate collect: {e}", file=sys.stderr)
        return 2
    why = check_writable(args.out, directory=True)
    if why:
        print(f"cellctl calibrate collect: --out {why}", file=sys.stderr)
        return 2
    try:
        names = _run_collect(cfg, args.camera, poses, board, args.out, args.speed, args.settle)
    except DeviceError as e:
        print(f"cellctl calibrate collect: device error: {e}", file=sys.stderr)
        return 3
    _emit({"dataset": str(args.out), "samples": names}, args.json, f"{len(names)} samples written to {args.out}")
    return 0


def _verify(args) -> int:
    import tempfile

    from cellctl.calibration.dataset import DatasetError, load_dataset
    from cellctl.calibration.store import CalibrationFileError, load_calibration
    from cellctl.calibration.targets import TargetError, load_board
    from cellctl.calibration.verify import verify_dataset
    from cellctl.errors import DeviceError

    try:
        cal = load_calibration(args.calibration)
        if args.dataset:
            ds_dir = args.dataset
        else:
            if not (args.poses and args.board):
                raise ValueError("give --dataset, or --poses and --board (with --config) for the online check")
            cfg = _load_cfg(args.config)
            if cfg is None:
                return 2
            board = load_board(args.board)
            poses = _read_poses(args.poses)
            ds_dir = args.out or tempfile.mkdtemp(prefix="cellctl-verify-")
            try:
                _run_collect(cfg, args.camera, poses, board, ds_dir, 0.1, 0.3)
            except DeviceError as e:
                print(f"cellctl calibrate verify: device error: {e}", file=sys.stderr)
                return 3
        ds = load_dataset(ds_dir)
        intr = None
        if ds.intrinsics is None and cal.intrinsics:
            from cellctl.frame import Intrinsics
            intr = Intrinsics.from_json(cal.intrinsics)
        out = verify_dataset(cal, ds, intr=intr)
    except (CalibrationFileError, DatasetError, TargetError, ValueError, OSError) as e:
        print(f"cellctl calibrate verify: {e}", file=sys.stderr)
        return 2
    ok = out["samples_checked"] > 0 and out["translation_mm_rms"] <= args.max_translation_mm \
        and out["rotation_deg_rms"] <= args.max_rotation_deg
    out["pass"] = bool(ok)
    text = (f"{out['samples_checked']} samples: " + (f"{out['rotation_deg_rms']:.3f} deg, {out['translation_mm_rms']:.2f} mm rms"
            if out["samples_checked"] else "board not found in any") + (" PASS" if ok else " FAIL"))
    _emit(out, args.json, text)
    return 0 if ok else 3
