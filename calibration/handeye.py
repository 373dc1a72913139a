"""Hand-eye calibration: board poses per sample, the OpenCV solvers, the joint refinement, residuals.

Eye-in-hand (camera on the tool, board fixed in the cell): solves T_tool_camera and T_base_target.
Eye-to-hand (camera fixed, board on the tool): solves T_base_camera and T_tool_target.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.frame import Intrinsics
from cellctl.geometry import T_to_json, inv_T, rotation_angle

from .dataset import Dataset, DatasetError, read_images
from .intrinsics import MIN_VIEWS_K3, calibrate_intrinsics
from .refine import RefineResult, refine_handeye
from .targets import (BoardObservation, Detector, QualityLimits, drop_outlier_corners, observe, reselect_corners,
                      resolve_dictionary)

log = logging.getLogger(__name__)

MODES = ("eye-in-hand", "eye-to-hand")
HANDEYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                   "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                   "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
RWHE_METHODS = {"rwhe_shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "rwhe_li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


class CalibrationFailed(RuntimeError):
    """Not enough good samples, or no solver gave a credible result."""


def names_for(mode: str) -> tuple[str, str]:
    """Names of (X, Y) for a mode."""
    return ("T_tool_camera", "T_base_target") if mode == "eye-in-hand" else ("T_base_camera", "T_tool_target")


def motion(T_base_tool: np.ndarray, mode: str) -> np.ndarray:
    """M_i of the chain T_cam_target = X^-1 M_i Y."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return inv_T(T_base_tool) if mode == "eye-in-hand" else np.asarray(T_base_tool, float)


def _split(Ts):
    return [T[:3, :3].copy() for T in Ts], [T[:3, 3].reshape(3, 1).copy() for T in Ts]


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, float)
    T[:3, 3] = np.asarray(t, float).ravel()
    return T


def mean_transform(Ts: list[np.ndarray]) -> np.ndarray:
    """Rotation mean (chordal) and translation mean of rigid transforms."""
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return _T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def solve_opencv(M: list[np.ndarray], C: list[np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every OpenCV solver on motions M_i and board poses C_i = T_cam_target_i. Returns
    method -> (X, Y); a solver that fails or returns non-finite values is left out."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    Rg, tg = _split([inv_T(m) for m in M])
    Rc, tc = _split(C)
    for name, flag in HANDEYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(Rg, tg, Rc, tc, method=flag)
        except cv2.error as e:
            log.warning("%s failed: %s", name, e)
            continue
        X = _T(R, t)
        if not np.all(np.isfinite(X)) or abs(np.linalg.det(X[:3, :3]) - 1) > 1e-3:
            continue
        Y = mean_transform([inv_T(m) @ X @ c for m, c in zip(M, C)])
        out[name] = (X, Y)
    Rw, tw = _split(C)
    Rb, tb = _split(M)
    for name, flag in RWHE_METHODS.items():
        try:
            R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(Rw, tw, Rb, tb, method=flag)
        except cv2.error as e:
            log.warning("%s failed: %s", name, e)
            continue
        X, Y = inv_T(_T(R_gc, t_gc)), inv_T(_T(R_bw, t_bw))
        if np.all(np.isfinite(X)) and np.all(np.isfinite(Y)):
            out[name] = (X, Y)
    return out


def pose_residuals(X: np.ndarray, Y: np.ndarray, M: list[np.ndarray], C: list[np.ndarray],
                   center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: angle (deg) between the predicted and the observed board pose, and distance
    (mm) between the predicted and the observed board centre (camera frame)."""
    Xi = inv_T(X)
    rot, tr = [], []
    for m, c in zip(M, C):
        P = Xi @ m @ Y
        rot.append(np.degrees(rotation_angle(P[:3, :3], c[:3, :3])))
        tr.append(1000 * np.linalg.norm((P[:3, :3] @ center + P[:3, 3]) - (c[:3, :3] @ center + c[:3, 3])))
    return np.array(rot), np.array(tr)


def reprojection_rms(X, Y, M, obs: list[BoardObservation], intr: Intrinsics) -> np.ndarray:
    """Per-sample RMS reprojection error (px) of the chain X^-1 M_i Y."""
    K, D = intr.K(), np.zeros(5) if intr.dist is None else np.asarray(intr.dist, float)
    out = []
    for m, o in zip(M, obs):
        T = inv_T(X) @ m @ Y
        pr, _ = cv2.projectPoints(o.detection.object_points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, D)
        out.append(np.sqrt(np.mean(np.sum((pr.reshape(-1, 2) - o.detection.image_points) ** 2, axis=1))))
    return np.array(out)


@dataclass
class HandEyeResult:
    mode: str
    X: np.ndarray
    Y: np.ndarray
    method: str
    intrinsics: Intrinsics
    intrinsics_source: str
    per_method: dict
    residuals: dict
    per_sample: list[dict]
    uncertainty: dict
    samples_used: int
    rejected: list[dict] = field(default_factory=list)
    board: dict = field(default_factory=dict)
    credibility: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        xn, yn = names_for(self.mode)
        return {"mode": self.mode, xn: T_to_json(self.X), yn: T_to_json(self.Y), "method": self.method,
                "residuals": self.residuals, "uncertainty": self.uncertainty, "samples_used": self.samples_used,
                "samples_rejected": self.rejected, "per_sample": self.per_sample, "per_method": self.per_method,
                "intrinsics": self.intrinsics.to_json(), "intrinsics_source": self.intrinsics_source,
                "board": self.board, "credibility": self.credibility}


def _summ(rot, tr, rms_px) -> dict:
    return {"rotation_deg_rms": float(np.sqrt(np.mean(rot ** 2))), "translation_mm_rms": float(np.sqrt(np.mean(tr ** 2))),
            "reprojection_px_rms": float(np.sqrt(np.mean(np.asarray(rms_px) ** 2)))}


def check_image_sizes(dataset: Dataset, images: list[np.ndarray]) -> None:
    """Raise DatasetError when an image's size differs from the given intrinsics' width x height
    (or, without intrinsics, from the first image's)."""
    intr = dataset.intrinsics
    for s, im in zip(dataset.samples, images):
        w, h = im.shape[1], im.shape[0]
        if intr is not None and (w, h) != (intr.width, intr.height):
            raise DatasetError(f"{dataset.root}: the intrinsics are for {intr.width}x{intr.height} images, but "
                               f"sample {s.name} is {w}x{h} (give the intrinsics of this camera mode, or leave "
                               "intrinsics.json out to calibrate them from the images)")
        if intr is None and (w, h) != (images[0].shape[1], images[0].shape[0]):
            raise DatasetError(f"{dataset.root}: images differ in size: sample {dataset.samples[0].name} is "
                               f"{images[0].shape[1]}x{images[0].shape[0]}, sample {s.name} is {w}x{h}")


def _too_few(n: int, need: int, rejected: list[dict], what: str = "good samples") -> str:
    return (f"only {n} {what} (need {need})" + ("; rejected: " if rejected else "")
            + "; ".join(f"{r['sample']}: {', '.join(r['reasons'])}" for r in rejected))


@dataclass(frozen=True)
class CredibilityLimits:
    """When a solution counts as credible. The reprojection error of the solution at the reported
    robot poses may be at most ``max_residual_px_ratio`` x the median per-sample PnP reprojection
    error (taken no lower than 0.1 px: what the corner detection explains) plus 3 sigma of the
    robot's accuracy seen in the image (focal length x (sigma_mm / board distance + sigma_rad));
    the rms pose residuals at most ``max_residual_deg`` and ``max_residual_mm``."""

    max_residual_deg: float = 2.0
    max_residual_mm: float = 10.0
    max_residual_px_ratio: float = 20.0

    def pixel_limit(self, pnp_px: float, intr: Intrinsics, distance_m: float, robot_sigma_mm: float,
                    robot_sigma_deg: float) -> float:
        """Largest credible reprojection rms (px) of a hand-eye solution."""
        f = 0.5 * (intr.fx + intr.fy)
        robot_px = 3 * f * (robot_sigma_mm * 1e-3 / max(distance_m, 1e-3) + np.radians(robot_sigma_deg))
        return self.max_residual_px_ratio * max(pnp_px, 0.1) + robot_px

    def problems(self, res: dict, px_limit: float, pnp_px: float) -> list[str]:
        """What makes residuals {rotation_deg_rms, translation_mm_rms, reprojection_px_rms} not credible."""
        out = []
        if not res["reprojection_px_rms"] <= px_limit:
            out.append(f"reprojection error {res['reprojection_px_rms']:.2f} px rms, more than the {px_limit:.2f} px "
                       f"the corner detection (PnP {pnp_px:.2f} px median) and the robot accuracy explain")
        if not res["rotation_deg_rms"] <= self.max_residual_deg:
            out.append(f"rotation residual {res['rotation_deg_rms']:.2f} deg rms > {self.max_residual_deg} deg")
        if not res["translation_mm_rms"] <= self.max_residual_mm:
            out.append(f"translation residual {res['translation_mm_rms']:.2f} mm rms > {self.max_residual_mm} mm")
        return out


def _best_linear(M, C, obs, intr, center):
    """The OpenCV solver with the lowest reprojection error: (name, residual summary) or None."""
    best = None
    for name, (X, Y) in solve_opencv(M, C).items():
        res = _summ(*pose_residuals(X, Y, M, C, center), reprojection_rms(X, Y, M, obs, intr))
        if best is None or res["reprojection_px_rms"] < best[1]["reprojection_px_rms"]:
            best = (name, res)
    return best


def calibrate_handeye(dataset: Dataset, mode: str, *, limits: QualityLimits | None = None,
                      refine_intrinsics: bool | None = None, min_samples: int = 3,
                      bootstrap: int = 0, seed: int = 0, robot_sigma_mm: float = 0.1,
                      robot_sigma_deg: float = 0.01, credibility: CredibilityLimits | None = None) -> HandEyeResult:
    """Full hand-eye calibration of a dataset.

    Steps: detect corners in every image; calibrate the intrinsics from the same images when the
    dataset gives none; board pose per sample by PnP and the sample checks (rejected samples carry
    their reasons); every OpenCV solver; joint refinement from the best of them (lowest
    reprojection error); samples whose reprojection error is far above the others are dropped once
    and the refinement repeated. refine_intrinsics: default True when the intrinsics came from the
    images. robot_sigma_mm / robot_sigma_deg: accuracy of the reported robot poses (1 sigma per
    axis) used by the refinement. bootstrap: number of resamplings of the samples for a bootstrap uncertainty (0 = off).
    credibility: limits on the refined solution's residuals (see CredibilityLimits); beyond them
    CalibrationFailed names the problems and, when the other mode's linear solution fits within
    them, that mode.
    Raises CalibrationFailed with fewer than ``min_samples`` good samples; DatasetError when the
    images do not match the given intrinsics' size.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    limits = limits or QualityLimits()
    rejected: list[dict] = [dict(r) for r in dataset.rejected]
    dataset, images, unreadable = read_images(dataset)
    rejected += [{"sample": name, "reasons": ["cannot read image.png"]} for name in unreadable]
    if len(dataset.samples) < min_samples:
        raise CalibrationFailed(_too_few(len(dataset.samples), min_samples, rejected, "readable samples"))
    check_image_sizes(dataset, images)
    spec = resolve_dictionary(dataset.board, images)
    detector = Detector(spec)
    dets = [detector.detect(im) for im in images]
    intr, intr_src = dataset.intrinsics, "given"
    calibrated = intr is None
    if calibrated:
        h, w = images[0].shape[:2]
        try:
            intr, rms = calibrate_intrinsics(dets, (w, h))
        except ValueError as e:
            raise CalibrationFailed(f"intrinsics: {e}") from None
        if refine_intrinsics is None:
            refine_intrinsics = True
    dets, windows = reselect_corners(dets, images, intr)
    dets, dropped = drop_outlier_corners(dets, intr)
    if calibrated:
        if any(dropped) or any(windows):   # calibrate again on the corners kept (and re-refined)
            try:
                intr, rms = calibrate_intrinsics(dets, (w, h))
            except ValueError as e:
                raise CalibrationFailed(f"intrinsics: {e}") from None
        intr_src = f"calibrated from the images (rms {rms:.3f} px)"
    refine_intrinsics = bool(refine_intrinsics)

    good: list[tuple[int, BoardObservation]] = []
    for i, (s, im, d) in enumerate(zip(dataset.samples, images, dets)):
        if d is None:
            rejected.append({"sample": s.name, "reasons": ["board not found"]})
            continue
        o = observe(im, d, intr, spec, limits)
        if not o.ok:
            rejected.append({"sample": s.name, "reasons": o.reasons})
            continue
        good.append((i, o))
    if len(good) < min_samples:
        raise CalibrationFailed(_too_few(len(good), min_samples, rejected))

    for _round in range(2):
        idx = [i for i, _ in good]
        obs = [o for _, o in good]
        M = [motion(dataset.samples[i].T_base_tool, mode) for i in idx]
        C = [o.T_cam_target for o in obs]
        sols = solve_opencv(M, C)
        if not sols:
            raise CalibrationFailed("no OpenCV hand-eye solver returned a result")
        per_method = {}
        for name, (X, Y) in sols.items():
            rot, tr = pose_residuals(X, Y, M, C, spec.center())
            rp = reprojection_rms(X, Y, M, obs, intr)
            per_method[name] = {names_for(mode)[0]: T_to_json(X), names_for(mode)[1]: T_to_json(Y),
                                "residuals": _summ(rot, tr, rp)}
        best = min(per_method, key=lambda k: per_method[k]["residuals"]["reprojection_px_rms"])
        X0, Y0 = sols[best]
        ref = refine_handeye([o.detection.object_points for o in obs], [o.detection.image_points for o in obs],
                             [dataset.samples[i].T_base_tool for i in idx], mode, X0, Y0, intr,
                             refine_intrinsics=refine_intrinsics, robot_sigma_mm=robot_sigma_mm,
                             robot_sigma_deg=robot_sigma_deg, fixed_intrinsics=_fixed_intrinsics(len(obs)))
        med = float(np.median(ref.per_sample_rms_px))
        bad = [k for k, e in enumerate(ref.per_sample_rms_px) if e > max(4 * med, 2 * limits.max_reprojection_px)]
        if _round == 0 and bad and len(good) - len(bad) >= min_samples:
            for k in bad:
                rejected.append({"sample": dataset.samples[idx[k]].name,
                                 "reasons": [f"inconsistent with the other samples (hand-eye reprojection "
                                             f"{ref.per_sample_rms_px[k]:.2f} px vs median {med:.2f} px)"]})
            good = [g for k, g in enumerate(good) if k not in bad]
            continue
        break

    intr_final = ref.intrinsics if refine_intrinsics else intr
    if refine_intrinsics:
        # board poses re-estimated with the refined intrinsics for the pose residuals
        C = [observe(images[i], o.detection, intr_final, spec, QualityLimits(0, 1e9, 1e9, 90)).T_cam_target
             for i, o in good]
    rot, tr = pose_residuals(ref.X, ref.Y, M, C, spec.center())
    residuals = _summ(rot, tr, ref.per_sample_rms_px)
    credibility = credibility or CredibilityLimits()
    pnp_px = float(np.median([o.reprojection_rms_px for o in obs]))
    dist_m = float(np.median([np.linalg.norm(c[:3, :3] @ spec.center() + c[:3, 3]) for c in C]))
    px_limit = credibility.pixel_limit(pnp_px, intr_final, dist_m, robot_sigma_mm, robot_sigma_deg)
    problems = credibility.problems(residuals, px_limit, pnp_px)
    if problems:
        other = MODES[1 - MODES.index(mode)]
        alt = _best_linear([motion(dataset.samples[i].T_base_tool, other) for i in idx], C, obs, intr_final,
                           spec.center())
        msg = f"no credible {mode} result from {len(good)} samples: " + "; ".join(problems)
        if alt is not None:
            a = alt[1]
            fit = (f"{alt[0]}: {a['rotation_deg_rms']:.3f} deg, {a['translation_mm_rms']:.2f} mm, "
                   f"{a['reprojection_px_rms']:.2f} px rms")
            if not credibility.problems(a, px_limit, pnp_px):
                msg += f". The data fit --mode {other} well ({fit}): wrong --mode?"
            else:
                msg += f". --mode {other} does not fit either ({fit}): check the robot poses and the board"
        raise CalibrationFailed(msg)
    cred = {"reprojection_px_limit": px_limit, "pnp_reprojection_px_median": pnp_px,
            "max_residual_deg": credibility.max_residual_deg, "max_residual_mm": credibility.max_residual_mm}
    per_method["refined"] = {names_for(mode)[0]: T_to_json(ref.X), names_for(mode)[1]: T_to_json(ref.Y),
                             "residuals": residuals, "initial": best}
    per_sample = [{"sample": dataset.samples[i].name, "corners": o.detection.count, "corners_dropped": dropped[i],
                   "reprojection_px_rms": float(e), "rotation_deg": float(a), "translation_mm": float(b),
                   "view_angle_deg": float(o.view_angle_deg),
                   "edge_width_px": None if o.edge_width_px is None else float(o.edge_width_px)}
                  for (i, o), e, a, b in zip(good, ref.per_sample_rms_px, rot, tr)]
    unc = _uncertainty(ref)
    if bootstrap > 0:
        unc["bootstrap"] = _bootstrap(ref, good, [dataset.samples[i].T_base_tool for i, _ in good], mode, intr,
                                      refine_intrinsics, bootstrap, seed, robot_sigma_mm, robot_sigma_deg)
    return HandEyeResult(mode, ref.X, ref.Y, f"joint refinement (from {best})", intr_final, intr_src, per_method,
                         residuals, per_sample, unc, len(good), rejected, spec.to_dict(), cred)


def _fixed_intrinsics(n_views: int) -> tuple[int, ...]:
    """Intrinsics held in the joint refinement: k3 with fewer views than the intrinsic calibration
    needs to fit it (the same model order as calibrate_intrinsics)."""
    return (8,) if n_views < MIN_VIEWS_K3 else ()


def _uncertainty(ref: RefineResult) -> dict:
    rx, tx = ref.sigma_X()
    ry, ty = ref.sigma_Y()
    return {"method": "covariance from the Jacobian (Huber-weighted, clustered by sample), 1 sigma",
            "rotation_deg": [float(v) for v in rx], "translation_mm": [float(v) for v in tx],
            "rotation_deg_total": float(np.linalg.norm(rx)), "translation_mm_total": float(np.linalg.norm(tx)),
            "target_rotation_deg": [float(v) for v in ry], "target_translation_mm": [float(v) for v in ty]}


def _bootstrap(ref: RefineResult, good, T_bt, mode, intr, refine_intrinsics, n: int, seed: int,
               sig_mm: float, sig_deg: float) -> dict:
    rng = np.random.default_rng(seed)
    dr, dt = [], []
    m = len(good)
    for _ in range(n):
        pick = rng.integers(0, m, m)
        if len(set(pick.tolist())) < 3:
            continue
        obs = [good[k][1] for k in pick]
        r = refine_handeye([o.detection.object_points for o in obs], [o.detection.image_points for o in obs],
                           [T_bt[k] for k in pick], mode, ref.X, ref.Y, intr, refine_intrinsics=refine_intrinsics,
                           robot_sigma_mm=sig_mm, robot_sigma_deg=sig_deg, fixed_intrinsics=_fixed_intrinsics(m))
        dr.append(Rotation.from_matrix(r.X[:3, :3] @ ref.X[:3, :3].T).as_rotvec())
        dt.append(r.X[:3, 3] - ref.X[:3, 3])
    dr, dt = np.degrees(np.array(dr)), 1000 * np.array(dt)
    return {"resamples": len(dr), "rotation_deg": [float(v) for v in dr.std(0)],
            "translation_mm": [float(v) for v in dt.std(0)]}
