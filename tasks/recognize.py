"""`recognize` task: find every instance of a model in a captured scene and report the poses."""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.errors import PerceptionFailed
from cellctl.tasks.base import Perception, StepResult, TaskContext

log = logging.getLogger(__name__)

_MODEL_CACHE: dict = {}


def _num(params: dict, key: str, default, lo: float, hi: float, kind=float):
    v = params.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{key} must be a number")
    if kind is int and int(v) != v:
        raise ValueError(f"{key} must be an integer")
    if not lo <= v <= hi:
        raise ValueError(f"{key} must be within [{lo}, {hi}], got {v}")
    return kind(v)


def validate_recognition_params(params: dict, known: set[str]) -> dict:
    """Shared checks of the recognize / pick params; returns normalised params."""
    from cellctl.vision.recognize import METHODS

    if not isinstance(params, dict):
        raise ValueError("params must be an object")
    unknown = sorted(set(params) - known)
    if unknown:
        raise ValueError(f"unknown params: {', '.join(unknown)}")
    model = params.get("model")
    if not isinstance(model, str) or not model:
        raise ValueError("model (path to a mesh or cloud file) is required")
    if not Path(model).is_file():
        raise ValueError(f"model file not found: {model}")
    units = params.get("units", "auto")
    if units not in ("m", "mm", "auto"):
        raise ValueError("units must be m, mm or auto")
    method = params.get("method", "ppf")
    methods = [m.strip() for m in method.split(",")] if isinstance(method, str) else None
    if not methods or any(m not in METHODS for m in methods):
        raise ValueError(f"method must be a comma-separated list of {', '.join(METHODS)}")
    return {"model": model, "units": units, "method": ",".join(methods),
            "max_instances": _num(params, "max_instances", 10, 1, 100, int),
            "min_score": _num(params, "min_score", 0.4, 0.0, 1.0)}


def load_model(path: str, units: str, params):
    """Prepared recognition model, cached per (path, mtime, units, sampling)."""
    from cellctl.vision import io as vio
    from cellctl.vision import recognize as rec

    key = (str(Path(path).resolve()), Path(path).stat().st_mtime, units, params.sample_rel, params.sample_step)
    if key not in _MODEL_CACHE:
        cloud, mesh = vio.read_model(path, units)
        _MODEL_CACHE[key] = (rec.prepare_model(mesh=mesh, params=params) if mesh is not None
                             else rec.prepare_model(cloud.points, cloud.normals, params=params))
    return _MODEL_CACHE[key]


def recognize_in_frame(ctx: TaskContext, p: dict):
    """Capture a frame and recognise the model in it: (frame, [instance dicts], time_ms)."""
    from cellctl.vision import recognize as rec

    frame = ctx.acquire() if ctx.acquire is not None else ctx.camera.capture(timeout=5.0)
    params = rec.RecognitionParams(methods=tuple(p["method"].split(",")), max_instances=p["max_instances"],
                                   min_score=p["min_score"])
    t0 = time.perf_counter()
    model = load_model(p["model"], p["units"], params)
    pts = np.asarray(frame.points, dtype=np.float64)
    try:
        found = rec.recognize(model, pts, params=params, viewpoint=(0.0, 0.0, 0.0))
    except ValueError as e:      # a scene without enough valid points (an empty or blocked view)
        raise PerceptionFailed(f"scene unusable: {e}") from None
    ms = 1000 * (time.perf_counter() - t0)
    T_bc = ctx.T_base_camera
    out = []
    for inst in found:
        d = {"T_camera_model": inst.T_scene_model, "score": inst.score, "fitness": inst.fitness,
             "rmse": inst.rmse, "method": inst.method}
        if T_bc is not None:
            d["T_base_model"] = np.asarray(T_bc) @ inst.T_scene_model
        out.append(d)
    return frame, model, out, ms


def _jsonable(obj: dict) -> dict:
    return {k: (np.asarray(v).round(9).tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.items()}


class RecognizeTask:
    """Recognise every instance of ``params.model`` in one capture and report poses (camera frame,
    and base frame when the calibration is known), best first. Params: model (path), units,
    method (ppf/fpfh/shot), max_instances, min_score."""

    name = "recognize"
    PARAMS = {"model", "units", "method", "max_instances", "min_score", "require"}

    def __init__(self, ctx: TaskContext) -> None:
        self.ctx = ctx
        self._done = False

    @staticmethod
    def validate_params(params: dict, config: Any) -> dict:
        p = validate_recognition_params(params, RecognizeTask.PARAMS)
        req = params.get("require", False)
        if not isinstance(req, bool):
            raise ValueError("require must be true or false")
        p["require"] = req
        return p

    def perceive(self, ctx: TaskContext) -> Perception:
        p = ctx.params
        frame, _model, found, ms = recognize_in_frame(ctx, p)
        if not found and p.get("require"):
            return Perception(ok=False, reason="no instance of the model found", frame=frame,
                              info={"time_ms": ms})
        return Perception(ok=True, objects=found, frame=frame, info={"time_ms": ms})

    def execute(self, ctx: TaskContext, perception: Perception) -> StepResult:
        self._done = True
        if not perception.ok:
            return StepResult(ok=False, reason=perception.reason)
        items = [_jsonable(o) for o in perception.objects]
        if ctx.report is not None:
            for it in items:
                ctx.report(it)
        return StepResult(ok=True, items=items)

    def done(self, ctx: TaskContext) -> bool:
        return self._done
