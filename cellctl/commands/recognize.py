"""`cellctl recognize`: every instance of a model in a cluttered scene cloud, with pose and confidence."""
from __future__ import annotations

import logging
import time

import numpy as np

from cellctl.commands import emit_json, fail, finite, occupied_cells

log = logging.getLogger("cellctl.recognize")


def add_arguments(p) -> None:
    p.add_argument("--model", required=True, help="model: mesh (.ply/.stl/.obj) or cloud (.pcd/.ply)")
    p.add_argument("--scene", required=True, help="scene cloud (.pcd/.ply), one view")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--max-instances", type=int, default=10, help="report at most N instances (default 10)")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto",
                   help="file units of model and scene (default auto)")
    p.add_argument("--model-units", choices=("m", "mm", "auto"), default=None, help="override --units for the model")
    p.add_argument("--scene-units", choices=("m", "mm", "auto"), default=None, help="override --units for the scene")
    p.add_argument("--method", default="ppf",
                   help="hypothesis generators, comma-separated: ppf, fpfh, shot (default ppf)")
    p.add_argument("--min-score", type=float, default=None, help="confidence needed to report an instance (0..1)")
    p.add_argument("--sample", type=float, default=None,
                   help="sampling step in metres (default 5%% of the model diameter)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not read or write the prepared model in the model cache "
                        "($CELLCTL_CACHE_DIR, else ~/.cache/cellctl/models; keyed by the model file's SHA-256)")
    p.add_argument("--viewpoint", default=None,
                   help="camera centre x,y,z in scene metres (default: from the pixel grid, else the origin)")


# a scene whose points fall into fewer cells of the model's fine sampling step than this cannot hold
# an instance (recognition needs 10 scene points after sampling)
MIN_SCENE_CELLS = 10


def _fail(args, msg: str, code: int = 2) -> int:
    return fail("recognize", msg, code, as_json=args.json)


def _n_tables(model) -> tuple:
    """What of ``model``'s prepared parts ``save_model`` stores (the PPF tables built, the near
    symmetries, the solid): the cache entry is written again when a call added one."""
    return (sum(1 for k in model._cache if isinstance(k, tuple) and k[0] == "ppf"),
            "near_sym" in model._cache, "interior" in model._cache)


def _cache_path(args, params):
    """Cache file of the prepared model: keyed by the model file's bytes, its units and the
    sampling parameters."""
    import hashlib

    from cellctl.vision import recognize as rec
    from cellctl.vision.models import default_cache_dir, mesh_sha256

    try:
        digest = mesh_sha256(args.model)
    except OSError:
        return None
    key = hashlib.sha256(f"{rec.MODEL_CACHE_VERSION}|{digest}|{args.model_units or args.units}|"
                         f"{params.sample_rel}|{params.sample_step}|{params.seed}".encode()).hexdigest()[:40]
    return default_cache_dir() / f"recognize-{key}.npz"


def run(args) -> int:
    from cellctl.vision import io as vio
    from cellctl.vision import recognize as rec

    t0 = time.perf_counter()
    if args.max_instances < 1:
        return _fail(args, "--max-instances must be >= 1")
    if args.min_score is not None and not 0.0 <= args.min_score <= 1.0:
        return _fail(args, "--min-score must be in [0, 1]")
    if args.sample is not None and not (finite(args.sample) and args.sample > 0):
        return _fail(args, "--sample must be > 0 (metres)")
    methods = tuple(m.strip() for m in args.method.split(",") if m.strip())
    bad = [m for m in methods if m not in rec.METHODS]
    if not methods or bad:
        return _fail(args, f"--method: unknown {', '.join(bad) or '(empty)'}; known: {', '.join(rec.METHODS)}")
    viewpoint = None
    if args.viewpoint is not None:
        try:
            viewpoint = [float(v) for v in args.viewpoint.split(",")]
            if len(viewpoint) != 3 or not np.isfinite(viewpoint).all():
                raise ValueError
        except ValueError:
            return _fail(args, "--viewpoint must be x,y,z in metres")
    try:
        with vio.quiet_stdout():
            cloud, mesh = vio.read_model(args.model, args.model_units or args.units)
            scene = vio.read_cloud(args.scene, args.scene_units or args.units)
    except vio.CloudIOError as e:
        return _fail(args, str(e))
    if len(scene) and float(np.ptp(scene.points, axis=0).max()) <= 0.0:
        return _fail(args, f"{args.scene}: scene has zero extent (all points at one place)")
    params = rec.RecognitionParams(methods=methods, max_instances=args.max_instances)
    if args.min_score is not None:
        params.min_score = args.min_score
    if args.sample is not None:
        params.sample_step = args.sample
    if viewpoint is None and scene.organized_shape is not None:
        vp = rec.estimate_viewpoint(scene.points, scene.grid_index, scene.organized_shape)
        if vp is not None:
            viewpoint = vp.tolist()
            log.info("viewpoint from the pixel grid: %s", np.round(vp, 4).tolist())
    cache = None if args.no_cache else _cache_path(args, params)
    model = None
    if cache is not None and cache.exists():
        try:
            model = rec.load_model(cache)
            log.info("prepared model from the cache %s", cache)
        except (OSError, ValueError, KeyError) as e:
            log.warning("model cache entry %s unreadable (%s); preparing the model again", cache, e)
    tables = _n_tables(model) if model is not None else None
    try:
        with vio.quiet_stdout():
            if model is None and mesh is not None:
                model = rec.prepare_model(mesh=mesh, params=params)
            elif model is None:
                model = rec.prepare_model(cloud.points, cloud.normals, params=params)
            cells = occupied_cells(scene.points, model.step / 2, MIN_SCENE_CELLS)
            if cells < MIN_SCENE_CELLS:
                log.warning("the scene (%.3g m across) spans %d cells of the model's %.3g m sampling step: "
                            "too small to hold an instance (units?); none reported",
                            float(np.ptp(scene.points, axis=0).max()), cells, model.step / 2)
                instances = []
            else:
                instances = rec.recognize(model, scene.points, params=params, viewpoint=viewpoint)
    except ValueError as e:
        return _fail(args, str(e))
    ms = 1000.0 * (time.perf_counter() - t0)
    if cache is not None and _n_tables(model) != tables:
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            rec.save_model(model, cache)
        except OSError as e:
            log.warning("cannot write the model cache %s: %s", cache, e)
    out = {"instances": [{"T_scene_model": i.T_scene_model.round(9).tolist(), "score": round(i.score, 6),
                          "fitness": round(i.fitness, 6), "rmse": round(i.rmse, 9), "method": i.method}
                         for i in instances],
           "time_ms": round(ms, 1)}
    if args.json:
        emit_json(out)
    else:
        print(f"{len(instances)} instance(s) in {ms:.0f} ms")
        for k, i in enumerate(instances):
            t = i.T_scene_model[:3, 3]
            print(f"  #{k}: score {i.score:.3f} fitness {i.fitness:.3f} rmse {1000 * i.rmse:.2f} mm "
                  f"t = [{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m ({i.method})")
    return 0
