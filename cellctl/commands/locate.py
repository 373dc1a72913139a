"""`cellctl locate`: pose of a model (cloud or CAD mesh) in a scene cloud, as one JSON object."""
from __future__ import annotations

import logging
import sys
import time

import numpy as np

log = logging.getLogger("cellctl.locate")

# a pose is credible when this much of the evidence agrees (see vision.quality.confidence)
MIN_CONFIDENCE = 0.35
MIN_FITNESS = 0.1
# a scene in fewer cells of the registration voxel than this cannot hold the model: exit 3
MIN_SCENE_CELLS = 10


def add_arguments(p) -> None:
    p.add_argument("--model", required=True, help="model: point cloud (.pcd/.ply) or mesh (.ply/.stl/.obj)")
    p.add_argument("--scene", required=True, help="scene point cloud (.pcd/.ply)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--units", choices=("m", "mm", "auto"), default="auto",
                   help="units of both files (auto: decided per file from its extents, logged)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC seed (identical inputs+seed, identical output)")
    p.add_argument("--min-confidence", type=float, default=MIN_CONFIDENCE,
                   help="refuse (exit 3) below this confidence [0..1]")
    p.add_argument("--cache-dir", default=None, help="model cache directory (default ~/.cache/cellctl/models)")


def run(args) -> int:
    from cellctl.commands import emit_json
    from cellctl.vision.io import CloudIOError

    t0 = time.perf_counter()
    if not 0.0 <= args.min_confidence <= 1.0:      # also refuses NaN
        print("cellctl locate: --min-confidence must be within 0..1", file=sys.stderr)
        return 2
    if not 0 <= args.seed < 2 ** 31:
        print("cellctl locate: --seed must be within 0..2147483647", file=sys.stderr)
        return 2
    try:
        result, info = locate_files(args.model, args.scene, units=args.units, seed=args.seed,
                                    cache_dir=args.cache_dir)
    except CloudIOError as e:
        print(f"cellctl locate: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"cellctl locate: no credible pose: {e}", file=sys.stderr)
        return 3
    q = result.quality
    ms = (time.perf_counter() - t0) * 1000.0
    log.info("fitness %.3f rmse %.5f m overlap %.3f confidence %.3f ambiguous %s (%.0f ms)",
             q["fitness"], result.rmse, q["overlap"], q["confidence"], q["ambiguous"], ms)
    if q["confidence"] < args.min_confidence or q["fitness"] < MIN_FITNESS:
        print(f"cellctl locate: no credible pose: confidence {q['confidence']:.3f} (min {args.min_confidence}), "
              f"fitness {q['fitness']:.3f}, overlap {q['overlap']:.3f}", file=sys.stderr)
        return 3
    if q["ambiguous"]:
        print(f"cellctl locate: warning: {q['equivalent_poses']} other pose(s) fit as well (symmetric part?)",
              file=sys.stderr)
    out = {"T_scene_model": [[float(x) for x in row] for row in result.T_scene_model],
           "fitness": float(q["fitness"]), "rmse": float(result.rmse), "time_ms": round(ms, 1)}
    if args.json:
        emit_json(out)
    else:
        print(f"T_scene_model = {out['T_scene_model']}\nfitness {out['fitness']:.3f}  rmse {out['rmse'] * 1000:.2f} mm"
              f"  confidence {q['confidence']:.2f}  time {ms:.0f} ms")
    return 0


def locate_files(model_path, scene_path, *, units: str = "auto", seed: int = 0, cache_dir=None):
    """Read a model and a scene file and locate the model. Returns (LocateResult, info dict).
    Raises io.CloudIOError for bad input, ValueError when no pose can be computed."""
    from cellctl.commands import occupied_cells
    from cellctl.vision.io import CloudIOError, quiet_stdout, read_cloud
    from cellctl.vision.models import ModelLibrary
    from cellctl.vision.register import LocateOptions, locate, prepare_fine_model

    lib = ModelLibrary(cache_dir)
    tpl = lib.template(model_path, units=units)
    scene = read_cloud(scene_path, units=units)
    if units == "auto":
        print(f"cellctl locate: model units: {tpl.unit_reason}", file=sys.stderr)
        print(f"cellctl locate: scene units: {scene.unit_reason}", file=sys.stderr)
        # cross-check: a model much larger than the whole scene was probably given in mm
        from cellctl.vision.preprocess import diameter

        sd = diameter(scene.points)
        if tpl.unit == "m" and tpl.diameter > 5 * sd and tpl.diameter / 1000 <= 2 * sd:
            print(f"cellctl locate: model units: a {tpl.diameter:.3g} m model in a {sd:.3g} m scene "
                  "-> taking the model as millimetres", file=sys.stderr)
            tpl = lib.template(model_path, units="mm")
    if len(tpl.points) < 10:
        raise CloudIOError(f"{model_path}: model has fewer than 10 points")
    if len(scene) < 10:
        raise CloudIOError(f"{scene_path}: scene has fewer than 10 points")
    for what, path, P in (("model", model_path, tpl.points), ("scene", scene_path, scene.points)):
        if float(np.ptp(np.asarray(P, dtype=float), axis=0).max()) <= 0.0:
            raise CloudIOError(f"{path}: {what} has zero extent (all points at one place)")
    opt = LocateOptions(seed=seed)
    D = tpl.diameter
    v = D / opt.voxel_divisor
    cells = occupied_cells(scene.points, v, MIN_SCENE_CELLS)
    if cells < MIN_SCENE_CELLS:
        raise ValueError(f"the scene ({float(np.ptp(scene.points, axis=0).max()):.3g} m across) spans {cells} cells "
                         f"of the {v:.3g} m registration voxel: too small to hold the model (units?)")
    with quiet_stdout():
        has_n = tpl.is_complete and len(tpl.normals) == len(tpl.points)
        feats = lib.features(tpl, v) if has_n else None
        fine = None
        if has_n:
            fine = prepare_fine_model(tpl.to_o3d(), max(D / 120.0, tpl.spacing), has_normals=True)
        views = lib.view_features(tpl, v, opt.view_features) if has_n and opt.view_features > 0 else None
        result = locate(tpl.to_o3d(), scene.points, model_has_normals=has_n, model_features=feats,
                        fine_model=fine, options=opt, model_view_features=views)
    return result, {"model_unit": tpl.unit, "scene_unit": scene.unit}
