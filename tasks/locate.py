"""`locate` task: pose of a workpiece in the robot base frame from its CAD model (or a model scan).

Request params: {"model": path (.ply/.stl/.obj mesh or .pcd/.ply cloud), "units": "auto"|"m"|"mm",
"min_confidence": 0..1 (default 0.35), "seed": int}. Result item:
{"T_base_model": 4x4, "T_camera_model": 4x4, "fitness", "rmse" (m), "confidence", "overlap",
"ambiguous", "time_ms"}. Settings under ``tasks.extra.locate`` in the config: "cache_dir"
(model/feature cache, default ~/.cache/cellctl/models), "min_confidence".
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from cellctl.errors import PerceptionFailed
from cellctl.geometry import T_to_json
from cellctl.tasks.base import Perception, StepResult, TaskContext

log = logging.getLogger(__name__)

PARAMS = {"model", "units", "min_confidence", "seed"}


def _extra(config, name: str) -> dict:
    tasks = getattr(config, "tasks", None)
    extra = getattr(tasks, "extra", None) or {}
    return dict(extra.get(name, {}))


def validate_model_params(params: dict, config, allowed: set, task: str) -> dict:
    """Common checks of a model-based request: model file exists with a supported suffix, units,
    min_confidence, seed. Returns the normalised subset; raises ValueError(reason)."""
    from cellctl.vision.io import CLOUD_SUFFIXES, MESH_SUFFIXES

    if not isinstance(params, dict):
        raise ValueError("params must be an object")
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(f"unknown params: {', '.join(sorted(unknown))}")
    model = params.get("model")
    if not isinstance(model, str) or not model:
        raise ValueError("params.model is required: path of the CAD mesh or model cloud")
    p = config.resolve(model) if hasattr(config, "resolve") else Path(model)
    if p.suffix.lower() not in set(CLOUD_SUFFIXES) | set(MESH_SUFFIXES):
        raise ValueError(f"params.model {model!r}: unsupported file type {p.suffix!r}")
    if not Path(p).is_file():
        raise ValueError(f"params.model {model!r}: no such file ({p})")
    units = params.get("units", "auto")
    if units not in ("auto", "m", "mm"):
        raise ValueError("params.units must be auto, m or mm")
    extra = _extra(config, task)
    mc = params.get("min_confidence", extra.get("min_confidence", 0.35))
    if isinstance(mc, bool) or not isinstance(mc, (int, float)) or not 0.0 <= mc <= 1.0:
        raise ValueError("params.min_confidence must be a number in [0, 1]")
    seed = params.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError("params.seed must be a non-negative integer")
    return {"model": str(p), "units": units, "min_confidence": float(mc), "seed": seed}


# prepared models (template, features, dense fine model, per-view features) kept in memory per
# model file: a daemon locating the same workpiece again reads and prepares nothing
_PREPARED: dict = {}
_PREPARED_LIMIT = 8
_PREPARED_LOCK = threading.Lock()


def _prepared_model(model: str, units: str, cache_dir, opt):
    """(template, FPFH features, fine model, per-view features) of a model file, kept in memory
    keyed by the file's resolved path, modification time, size and inode (a rewritten file is
    prepared again) and the settings they depend on."""
    from cellctl.vision.models import ModelLibrary
    from cellctl.vision.register import prepare_fine_model

    lib = ModelLibrary(cache_dir)
    try:
        path = Path(model).resolve()
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size, st.st_ino, units, str(lib.cache_dir),
               float(opt.voxel_divisor), int(opt.view_features))
    except OSError:
        key = None                      # the library reports the unreadable file
    with _PREPARED_LOCK:
        hit = _PREPARED.get(key) if key is not None else None
    if hit is not None:
        return hit
    tpl = lib.template(model, units=units)
    has_n = tpl.is_complete and len(tpl.normals) == len(tpl.points)
    feats = lib.features(tpl, tpl.diameter / opt.voxel_divisor) if has_n else None
    fine = prepare_fine_model(tpl.to_o3d(), max(tpl.diameter / 120.0, tpl.spacing), has_normals=True) if has_n else None
    views = (lib.view_features(tpl, tpl.diameter / opt.voxel_divisor, opt.view_features)
             if has_n and opt.view_features > 0 else None)
    entry = (tpl, feats, fine, views)
    with _PREPARED_LOCK:
        if key is None:
            return entry
        if len(_PREPARED) >= _PREPARED_LIMIT:
            _PREPARED.pop(next(iter(_PREPARED)))
        _PREPARED[key] = entry
    return entry


def locate_in_points(points: np.ndarray, model: str, *, units: str = "auto", seed: int = 0,
                     cache_dir=None):
    """Locate a model file in camera-frame points (N x 3, metres). Returns (LocateResult, template).
    Raises io.CloudIOError for a bad model file, ValueError when no pose can be computed. The
    prepared model is kept in memory per file (see ``_prepared_model``)."""
    from cellctl.vision.register import LocateOptions, locate

    opt = LocateOptions(seed=seed)
    tpl, feats, fine, views = _prepared_model(model, units, cache_dir, opt)
    has_n = tpl.is_complete and len(tpl.normals) == len(tpl.points)
    res = locate(tpl.to_o3d(), np.asarray(points, dtype=np.float64), model_has_normals=has_n,
                 model_features=feats, fine_model=fine, options=opt, model_view_features=views)
    return res, tpl


def perceive_model(ctx: TaskContext, task: str) -> Perception:
    """Capture (or take the daemon's frame), locate ctx.params["model"], check confidence."""
    from cellctl.vision.io import CloudIOError

    frame = ctx.frame
    if frame is None and ctx.acquire is not None:
        frame = ctx.acquire()
    if frame is None or getattr(frame, "points", None) is None or len(frame.points) < 10:
        return Perception(False, reason="no point cloud from the camera")
    if ctx.T_base_camera is None:
        return Perception(False, reason="no camera-to-base transform (calibration) for this camera")
    prm = ctx.params
    t0 = time.perf_counter()
    try:
        res, tpl = locate_in_points(frame.points, prm["model"], units=prm.get("units", "auto"),
                                    seed=prm.get("seed", 0), cache_dir=_extra(ctx.config, task).get("cache_dir"))
    except CloudIOError as e:
        raise PerceptionFailed(f"model unusable: {e}") from None
    except ValueError as e:
        return Perception(False, reason=f"no pose: {e}", frame=frame)
    ms = (time.perf_counter() - t0) * 1000.0
    q = res.quality
    log.info("%s: fitness %.3f rmse %.4f m confidence %.3f in %.0f ms", task, q["fitness"], res.rmse,
             q["confidence"], ms)
    if q["confidence"] < prm.get("min_confidence", 0.35):
        return Perception(False, reason=f"no credible pose of {Path(prm['model']).name}: confidence "
                                        f"{q['confidence']:.2f} < {prm.get('min_confidence', 0.35):.2f} "
                                        f"(fitness {q['fitness']:.2f}, overlap {q['overlap']:.2f})", frame=frame)
    T_base_model = np.asarray(ctx.T_base_camera) @ res.T_scene_model
    obj = {"T_base_model": T_base_model, "T_camera_model": res.T_scene_model, "fitness": q["fitness"],
           "rmse": res.rmse, "confidence": q["confidence"], "overlap": q["overlap"],
           "ambiguous": q["ambiguous"], "time_ms": round(ms, 1), "diameter": tpl.diameter}
    return Perception(True, objects=[obj], frame=frame, info={"locate_ms": ms})


def item_of(obj: dict) -> dict:
    """JSON-ready result item of a located model."""
    return {"T_base_model": T_to_json(obj["T_base_model"]), "T_camera_model": T_to_json(obj["T_camera_model"]),
            "fitness": float(obj["fitness"]), "rmse": float(obj["rmse"]), "confidence": float(obj["confidence"]),
            "overlap": float(obj["overlap"]), "ambiguous": bool(obj["ambiguous"]), "time_ms": obj["time_ms"]}


class LocateTask:
    """Report the pose of one workpiece in the base frame; no motion."""

    name = "locate"

    @staticmethod
    def validate_params(params: dict, config) -> dict:
        return validate_model_params(params, config, PARAMS, "locate")

    def __init__(self, ctx: TaskContext):
        self.finished = False

    def perceive(self, ctx: TaskContext) -> Perception:
        return perceive_model(ctx, "locate")

    def execute(self, ctx: TaskContext, perception: Perception) -> StepResult:
        item = item_of(perception.objects[0])
        if ctx.report is not None:
            ctx.report(item)
        self.finished = True
        return StepResult(True, items=[item])

    def done(self, ctx: TaskContext) -> bool:
        return self.finished
