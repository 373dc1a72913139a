"""Calibration check: predicted vs observed board pose on new samples, and for depth cameras the
board plane in the point cloud vs the calibrated prediction."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from cellctl.frame import Intrinsics, depth_to_points
from cellctl.geometry import inv_T, rotation_angle

from .dataset import Dataset, read_images
from .handeye import check_image_sizes, motion
from .store import CalibrationResult
from .targets import Detector, QualityLimits, observe, resolve_dictionary


def predicted_board_pose(cal: CalibrationResult, T_base_tool: np.ndarray) -> np.ndarray:
    """T_cam_target predicted by the calibration for a robot pose."""
    if cal.T_target is None:
        raise ValueError("calibration file holds no target transform; verification needs it")
    return inv_T(cal.T) @ motion(T_base_tool, cal.mode) @ cal.T_target


def board_plane_check(depth_m: np.ndarray, intr: Intrinsics, T_cam_target: np.ndarray, board_w: float,
                      board_h: float) -> dict | None:
    """Fit a plane to the depth points inside the predicted board outline and compare it with the
    predicted board plane: normal angle (deg) and distance of the board centre to the fitted
    plane (mm). None when too few points fall inside."""
    corners = np.array([[0, 0, 0], [board_w, 0, 0], [board_w, board_h, 0], [0, board_h, 0]], float)
    # shrink the outline by 15 % so edge pixels (mixed depth) stay out
    c = corners.mean(0)
    corners = c + 0.7 * (corners - c)
    pc = corners @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    if np.any(pc[:, 2] <= 0):
        return None
    uv = np.stack([intr.fx * pc[:, 0] / pc[:, 2] + intr.cx, intr.fy * pc[:, 1] / pc[:, 2] + intr.cy], 1)
    mask = np.zeros(depth_m.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
    d = np.where(mask.astype(bool), depth_m, 0)
    pts = depth_to_points(d, intr).astype(np.float64)
    if len(pts) < 30:
        return None
    m = pts.mean(0)
    _u, _s, vt = np.linalg.svd(pts - m, full_matrices=False)
    nrm = vt[2]
    n_pred = T_cam_target[:3, 2]
    ang = np.degrees(np.arccos(min(1.0, abs(float(nrm @ n_pred)))))
    centre = T_cam_target[:3, :3] @ c + T_cam_target[:3, 3]
    return {"points": int(len(pts)), "normal_deg": float(ang), "centre_to_plane_mm": float(1000 * abs((centre - m) @ nrm))}


def verify_dataset(cal: CalibrationResult, dataset: Dataset, *, intr: Intrinsics | None = None) -> dict:
    """Compare the calibration's prediction with every sample of a dataset (ideally poses not used
    for the calibration). Returns per-sample errors and their RMS (rotation deg, board centre mm,
    reprojection px); with depth.png in a sample also the depth plane check. Sample folders the
    dataset could not load and unreadable images are listed in "skipped"; images of another size
    than the intrinsics raise DatasetError."""
    intr = intr or dataset.intrinsics
    if intr is None and cal.intrinsics:
        intr = Intrinsics.from_json(cal.intrinsics)
    if intr is None:
        raise ValueError("verification needs intrinsics (dataset intrinsics.json or the calibration file)")
    skipped = [{"sample": r["sample"], "reason": ", ".join(r["reasons"])} for r in dataset.rejected]
    dataset, images, unreadable = read_images(dataset)
    skipped += [{"sample": name, "reason": "cannot read image.png"} for name in unreadable]
    check_image_sizes(replace(dataset, intrinsics=intr), images)
    spec = resolve_dictionary(dataset.board, images)
    det = Detector(spec)
    rows = []
    for s, im in zip(dataset.samples, images):
        o = observe(im, det.detect(im), intr, spec, QualityLimits(4, 1e9, 1e9, 89))
        if o is None or not np.isfinite(o.reprojection_rms_px):
            skipped.append({"sample": s.name, "reason": "board not found"})
            continue
        P = predicted_board_pose(cal, s.T_base_tool)
        c = spec.center()
        dt = 1000 * np.linalg.norm((P[:3, :3] @ c + P[:3, 3]) - (o.T_cam_target[:3, :3] @ c + o.T_cam_target[:3, 3]))
        K, D = intr.K(), np.zeros(5) if intr.dist is None else np.asarray(intr.dist)
        pr, _ = cv2.projectPoints(o.detection.object_points, cv2.Rodrigues(P[:3, :3])[0], P[:3, 3], K, D)
        rp = float(np.sqrt(np.mean(np.sum((pr.reshape(-1, 2) - o.detection.image_points) ** 2, 1))))
        row = {"sample": s.name, "rotation_deg": float(np.degrees(rotation_angle(P[:3, :3], o.T_cam_target[:3, :3]))),
               "translation_mm": float(dt), "reprojection_px": rp}
        dpath = Path(s.image_path).with_name("depth.png")
        if dpath.exists():
            depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
            if depth is not None:
                pc = board_plane_check(depth.astype(np.float32) / 1000.0, intr, P,
                                       spec.squares_x * spec.square_length, spec.squares_y * spec.square_length)
                if pc is not None:
                    row["depth_plane"] = pc
        rows.append(row)
    out = {"samples": rows, "skipped": skipped, "samples_checked": len(rows)}
    if rows:
        out["rotation_deg_rms"] = float(np.sqrt(np.mean([r["rotation_deg"] ** 2 for r in rows])))
        out["translation_mm_rms"] = float(np.sqrt(np.mean([r["translation_mm"] ** 2 for r in rows])))
        out["reprojection_px_rms"] = float(np.sqrt(np.mean([r["reprojection_px"] ** 2 for r in rows])))
        dp = [r["depth_plane"] for r in rows if "depth_plane" in r]
        if dp:
            out["depth_plane_normal_deg_rms"] = float(np.sqrt(np.mean([d["normal_deg"] ** 2 for d in dp])))
            out["depth_plane_distance_mm_rms"] = float(np.sqrt(np.mean([d["centre_to_plane_mm"] ** 2 for d in dp])))
    return out
