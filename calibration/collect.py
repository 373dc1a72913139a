"""Data collection through the drivers: move the robot through planned poses, capture the board
image at each, and write a dataset in the project layout (see calibration.dataset)."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from cellctl.frame import Frame

from .dataset import write_board, write_intrinsics, write_sample
from .targets import BoardSpec, Detection, Detector

log = logging.getLogger(__name__)


def frame_image(frame: Frame) -> np.ndarray:
    """The image to detect the board in: the intensity image (e.g. a ToF camera's), else colour.
    Raises ValueError when the frame has neither."""
    if frame.intensity is not None:
        return np.asarray(frame.intensity)
    if frame.color is not None:
        return np.asarray(frame.color)
    raise ValueError(f"camera {frame.camera_id!r} delivered no intensity or colour image")


def _same_view(a: Detection | None, b: Detection | None, tol_px: float) -> bool:
    if a is None or b is None:
        return a is None and b is None
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 4 or len(common) < 0.8 * max(a.count, b.count):
        return False
    return float(np.median(np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1))) <= tol_px


def capture_at_rest(camera, detector: Detector | None, *, timeout: float = 5.0, max_frames: int = 5,
                    tol_px: float = 0.5) -> tuple[Frame, np.ndarray]:
    """A frame taken with the robot at rest: frames are captured until two in a row show the board
    at the same place (median corner shift <= tol_px px, or the board in neither); the second is
    returned with its image. A frame that was being exposed or rendered while the robot still moved
    (a streaming camera delivers it after the stop) shows the board elsewhere and is dropped.
    detector None (board dictionary not known yet): the first frame is dropped, the second kept."""
    frame = camera.capture(timeout=timeout)
    img = frame_image(frame)
    if detector is None:
        frame = camera.capture(timeout=timeout)
        return frame, frame_image(frame)
    det = detector.detect(img)
    for _ in range(max_frames - 1):
        nxt = camera.capture(timeout=timeout)
        nimg = frame_image(nxt)
        ndet = detector.detect(nimg)
        same = _same_view(det, ndet, tol_px)
        frame, img, det = nxt, nimg, ndet
        if same:
            return frame, img
    log.warning("the board image did not settle within %d frames; keeping the last one", max_frames)
    return frame, img


def collect(robot, camera, poses: list[np.ndarray], out_dir: str | Path, board: BoardSpec, *,
            speed: float = 0.1, accel: float = 0.5, settle: float = 0.3, timeout: float = 5.0,
            save_depth: bool = True) -> list[str]:
    """Move to each pose (move_l; speed m/s, accel m/s^2), wait ``settle`` s, read the actual tool
    pose and capture a frame taken at rest (see capture_at_rest); write samples/<name>/{image.png, pose.json} (+ depth.png, uint16 mm,
    when the frame has depth), board.yaml and intrinsics.json (from the first frame's intrinsics).
    The drivers must be configured and active. Returns the sample names written."""
    out = Path(out_dir)
    write_board(out, board)
    names = []
    intr_written = False
    detector = Detector(board) if board.type == "chessboard" or board.dictionary else None
    for k, T in enumerate(poses):
        log.info("pose %d/%d", k + 1, len(poses))
        robot.move_l(np.asarray(T, float), speed=speed, accel=accel)
        time.sleep(settle)
        T_actual = np.asarray(robot.tcp_pose(), float)
        frame, img = capture_at_rest(camera, detector, timeout=timeout)
        if img.dtype != np.uint8 and img.dtype != np.uint16:
            img = np.clip(img, 0, 65535).astype(np.uint16)
        name = f"pose_{k:03d}"
        d = write_sample(out, name, img, T_actual, T_base_tool_commanded=np.asarray(T, float).tolist(),
                         stamp=float(frame.stamp), camera_id=frame.camera_id)
        if save_depth and frame.depth is not None:
            import cv2
            cv2.imwrite(str(d / "depth.png"), np.clip(np.nan_to_num(frame.depth) * 1000.0, 0, 65535).astype(np.uint16))
        if frame.intrinsics is not None and not intr_written:
            write_intrinsics(out, frame.intrinsics)
            intr_written = True
        names.append(name)
    (out / "collect.json").write_text(json.dumps({"samples": names, "camera": getattr(camera, "name", ""),
                                                  "robot": getattr(robot, "name", "")}, indent=1))
    return names
