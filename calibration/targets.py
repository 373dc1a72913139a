"""Calibration targets: ChArUco and chessboard boards, corner detection, board pose by PnP, sample checks.

Board frame: OpenCV's CharucoBoard frame (origin at the outer corner of the first square, x along
squares_x, y along squares_y, z into the board). A chessboard uses the same frame: its inner
corner (i, j) sits at ((i + 1) * square_length, (j + 1) * square_length, 0).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from cellctl.frame import Intrinsics

log = logging.getLogger(__name__)

# tried in this order when a board file names no dictionary
CANDIDATE_DICTIONARIES = ("DICT_6X6_250", "DICT_5X5_100", "DICT_4X4_50", "DICT_7X7_250", "DICT_ARUCO_ORIGINAL",
                          "DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000")


class TargetError(ValueError):
    """A board definition is invalid."""


def _dictionary_ids() -> dict[int, str]:
    ids: dict[int, str] = {}
    for n in sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")):
        v = getattr(cv2.aruco, n)
        if isinstance(v, int) and (v not in ids or n.upper() == n):
            ids[v] = n                      # the upper-case spelling of aliases (DICT_APRILTAG_36H11)
    return ids


DICTIONARY_IDS = _dictionary_ids()


def dictionary_name(d) -> str:
    """Name of a predefined ArUco dictionary given by its name ("DICT_5X5_100", case-insensitive)
    or by its OpenCV id (the value of cv2.aruco.DICT_*, e.g. 5). Raises TargetError otherwise."""
    if isinstance(d, bool):
        raise TargetError(f"ArUco dictionary must be a DICT_* name or an OpenCV dictionary id, got {d!r}")
    if isinstance(d, str) and d.strip().lstrip("+").isdigit():
        d = int(d)
    if isinstance(d, int):
        if d not in DICTIONARY_IDS:
            raise TargetError(f"unknown ArUco dictionary id {d} (OpenCV ids are "
                              f"{min(DICTIONARY_IDS)}-{max(DICTIONARY_IDS)}: "
                              + ", ".join(f"{k} {v}" for k, v in sorted(DICTIONARY_IDS.items())) + ")")
        return DICTIONARY_IDS[d]
    if isinstance(d, str):
        name = d.strip()
        if not name.upper().startswith("DICT_"):
            name = "DICT_" + name
        for n in DICTIONARY_IDS.values():
            if n.upper() == name.upper():
                return n
        raise TargetError(f"unknown ArUco dictionary {d!r} (known: {', '.join(v for _, v in sorted(DICTIONARY_IDS.items()))}; "
                          "or give the OpenCV id, e.g. 5 for DICT_5X5_100)")
    raise TargetError(f"ArUco dictionary must be a DICT_* name or an OpenCV dictionary id, got {d!r}")


MAX_SQUARE_M = 1.0          # a board square longer than this is a unit error (mm given for m)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board. Lengths in metres. ``dictionary`` None = find it from the images."""

    type: str = "charuco"
    squares_x: int = 5
    squares_y: int = 7
    square_length: float = 0.04
    marker_length: float = 0.03
    dictionary: str | None = "DICT_6X6_250"    # a DICT_* name; an OpenCV id (int) is turned into its name
    legacy_pattern: bool = False

    def __post_init__(self):
        if self.type not in ("charuco", "chessboard"):
            raise TargetError(f"board type must be charuco or chessboard, got {self.type!r}")
        if self.squares_x < 2 or self.squares_y < 2 or (self.type == "chessboard" and min(self.squares_x, self.squares_y) < 3):
            raise TargetError("board needs at least 2 x 2 squares (chessboard: 3 x 3)")
        if not self.square_length > 0:
            raise TargetError("square_length must be > 0 (metres)")
        if self.square_length > MAX_SQUARE_M:
            raise TargetError(f"square_length {self.square_length:g} is not in metres (a square longer than "
                              f"{MAX_SQUARE_M:g} m); board lengths are in metres, e.g. 0.04")
        if self.type == "charuco":
            if not 0 < self.marker_length < self.square_length:
                raise TargetError("marker_length must be > 0 and smaller than square_length")
            if self.dictionary is not None:
                object.__setattr__(self, "dictionary", dictionary_name(self.dictionary))

    @classmethod
    def from_dict(cls, d: dict) -> "BoardSpec":
        """From a board.yaml mapping: {type, squares_x, squares_y, square_length, marker_length,
        dictionary[, legacy_pattern]}; also ``board_size: [x, y]`` instead of squares_x/_y."""
        if not isinstance(d, dict):
            raise TargetError("board definition must be a mapping")
        d = dict(d)
        if "board_size" in d:
            bs = d.pop("board_size")
            if not (isinstance(bs, (list, tuple)) and len(bs) == 2):
                raise TargetError("board_size must be [squares_x, squares_y]")
            d.setdefault("squares_x", bs[0])
            d.setdefault("squares_y", bs[1])
        known = {"type", "squares_x", "squares_y", "square_length", "marker_length", "dictionary", "legacy_pattern"}
        unknown = sorted(set(d) - known - {"margin", "T_base_board", "T_tool_board"})
        if unknown:
            raise TargetError(f"unknown board keys: {', '.join(unknown)}")
        try:
            typ = str(d.get("type", "charuco"))
            return cls(type=typ, squares_x=int(d["squares_x"]), squares_y=int(d["squares_y"]),
                       square_length=float(d["square_length"]),
                       marker_length=float(d.get("marker_length", 0.0 if typ == "chessboard" else float("nan"))),
                       dictionary=d.get("dictionary") if typ == "charuco" else None,
                       legacy_pattern=bool(d.get("legacy_pattern", False)))
        except KeyError as e:
            raise TargetError(f"board definition misses key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            if isinstance(e, TargetError):
                raise
            raise TargetError(f"bad board definition: {e}") from None

    def to_dict(self) -> dict:
        d = {"type": self.type, "squares_x": self.squares_x, "squares_y": self.squares_y,
             "square_length": self.square_length}
        if self.type == "charuco":
            d.update(marker_length=self.marker_length, dictionary=self.dictionary)
            if self.legacy_pattern:
                d["legacy_pattern"] = True
        return d

    def with_dictionary(self, name: str) -> "BoardSpec":
        return BoardSpec(self.type, self.squares_x, self.squares_y, self.square_length, self.marker_length,
                         name, self.legacy_pattern)

    def cv_board(self):
        """cv2.aruco.CharucoBoard of this spec (charuco only)."""
        if self.type != "charuco":
            raise TargetError("only a charuco board has a cv2.aruco board")
        if self.dictionary is None:
            raise TargetError("board dictionary unknown: call resolve_dictionary first")
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length, self.marker_length,
                                   cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)))
        if self.legacy_pattern:
            b.setLegacyPattern(True)
        return b

    def corner_points(self) -> np.ndarray:
        """All inner corners in the board frame, (N x 3) metres, indexed by corner id."""
        nx, ny, s = self.squares_x - 1, self.squares_y - 1, self.square_length
        j, i = np.mgrid[0:ny, 0:nx]
        return np.stack([(i.ravel() + 1) * s, (j.ravel() + 1) * s, np.zeros(nx * ny)], axis=1)

    def center(self) -> np.ndarray:
        """Centre of the pattern in the board frame, metres."""
        return np.array([self.squares_x * self.square_length / 2, self.squares_y * self.square_length / 2, 0.0])


def load_board(path: str | Path) -> BoardSpec:
    """Read a board.yaml."""
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise TargetError(f"{p}: board file not found") from None
    except yaml.YAMLError as e:
        raise TargetError(f"{p}: not valid YAML: {e}") from None
    try:
        return BoardSpec.from_dict(d)
    except TargetError as e:
        raise TargetError(f"{p}: {e}") from None


@dataclass
class Detection:
    """Detected corners of one image: ``ids`` (N,), ``image_points`` (N x 2 px), ``object_points``
    (N x 3 m, board frame)."""

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    markers: int = 0

    @property
    def count(self) -> int:
        return len(self.ids)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey image from grey/BGR/BGRA of uint8 or uint16 (uint16 scaled by its 99.5th percentile)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        f = img.astype(np.float32)
        hi = float(np.percentile(f, 99.5)) or 1.0
        img = np.clip(f * (255.0 / hi), 0, 255).astype(np.uint8)
    return img


class Detector:
    """Finds board corners in images (ChArUco via cv2.aruco.CharucoDetector, chessboard via
    cv2.findChessboardCornersSB)."""

    def __init__(self, spec: BoardSpec):
        self.spec = spec
        self._det = None
        if spec.type == "charuco":
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            cp = cv2.aruco.CharucoParameters()
            cp.tryRefineMarkers = True
            self._det = cv2.aruco.CharucoDetector(spec.cv_board(), cp, params)

    def detect(self, image: np.ndarray) -> Detection | None:
        """Corners of one image, or None when the board is not found."""
        gray = to_gray(image)
        pts3 = self.spec.corner_points()
        if self.spec.type == "chessboard":
            size = (self.spec.squares_x - 1, self.spec.squares_y - 1)
            ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None
            c = corners.reshape(-1, 2).astype(np.float64)
            ids = np.arange(len(c))
            return Detection(ids, c, pts3[ids], 0)
        cc, ci, _mc, mi = self._det.detectBoard(gray)
        if cc is None or ci is None or len(ci) == 0:
            return None
        ids = ci.reshape(-1).astype(int)
        c = cc.reshape(-1, 2).astype(np.float64)
        # CharucoDetector already refines the corners to sub-pixel accuracy; a second
        # cornerSubPix with a wider window picks up marker edges and biases them
        return Detection(ids, c, pts3[ids], 0 if mi is None else len(mi))


def resolve_dictionary(spec: BoardSpec, images, max_images: int = 3) -> BoardSpec:
    """When ``spec.dictionary`` is None, find the dictionary that detects the most corners."""
    if spec.type != "charuco" or spec.dictionary is not None:
        return spec
    imgs = [to_gray(im) for im in images[:max_images]]
    best, best_n = None, 0
    for name in CANDIDATE_DICTIONARIES:
        cand = spec.with_dictionary(name)
        det = Detector(cand)
        n = sum((d.count if (d := det.detect(im)) is not None else 0) for im in imgs)
        if n > best_n:
            best, best_n = cand, n
    if best is None:
        raise TargetError("board dictionary not given and none of the common dictionaries matches the images")
    log.info("board dictionary found from the images: %s", best.dictionary)
    return best


# ---------------------------------------------------------------- board pose and sample checks
@dataclass
class QualityLimits:
    """Thresholds of the sample checks. Units: corners, px, px, degrees."""

    min_corners: int = 6
    max_reprojection_px: float = 1.5
    max_edge_width_px: float = 5.0
    max_view_angle_deg: float = 70.0


@dataclass
class BoardObservation:
    """Board pose in one image: T_cam_target (4x4, m), per-corner residuals, quality figures."""

    detection: Detection
    T_cam_target: np.ndarray
    reprojection_rms_px: float
    view_angle_deg: float
    edge_width_px: float | None = None
    reasons: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.reasons


def _K_D(intr: Intrinsics):
    return intr.K(), (np.zeros(5) if intr.dist is None else np.asarray(intr.dist, dtype=float))


def board_pose(det: Detection, intr: Intrinsics) -> tuple[np.ndarray, float]:
    """T_cam_target by PnP (IPPE for a plane, then Levenberg-Marquardt), and the RMS
    reprojection error in pixels."""
    K, D = _K_D(intr)
    obj = det.object_points.astype(np.float64)
    img = det.image_points.astype(np.float64)
    n, rvs, tvs, errs = cv2.solvePnPGeneric(obj, img, K, D, flags=cv2.SOLVEPNP_IPPE)
    if not n:
        raise ValueError("PnP failed")
    k = int(np.argmin(np.asarray(errs).ravel())) if errs is not None else 0
    rv, tv = cv2.solvePnPRefineLM(obj, img, K, D, rvs[k].copy(), tvs[k].copy())
    proj, _ = cv2.projectPoints(obj, rv, tv, K, D)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rv)[0]
    T[:3, 3] = tv.ravel()
    return T, rms


# half-windows (px) of the second sub-pixel refinement tried on every view (0 = as detected)
REFINE_HALF_WINDOWS = (3, 5)
# a re-refined set replaces the corners only when a rigid board explains it this much better (rms
# ratio): a biased detection shows as a large drop, noise-level differences are left alone
RESELECT_GAIN = 0.7


def reselect_corners(detections: list[Detection | None], images, intr: Intrinsics, *,
                     half_windows=REFINE_HALF_WINDOWS) -> tuple[list[Detection | None], list[int]]:
    """Per view, the corners as the detector gave them or refined again by ``cv2.cornerSubPix``
    with each half-window in ``half_windows``, whichever set a rigid board explains best (lowest
    PnP reprojection rms with ``intr``). The detector's own refinement window depends on the
    board's layout in the image and can lock onto marker edges (0.15 px rms off on some blurred
    views, 0.04 px after a 5 px re-refinement), while on others a wider window is what picks up
    the marker edges; the board model tells which. Returns (detections, the half-window chosen
    per view, 0 = as detected)."""
    out = list(detections)
    chosen = [0] * len(out)
    for i, (d, im) in enumerate(zip(detections, images)):
        if d is None or d.count < 6:
            continue
        try:
            best_rms = board_pose(d, intr)[1]
        except (ValueError, cv2.error):
            continue
        gray = to_gray(im)
        for w in half_windows:
            c = cv2.cornerSubPix(gray, d.image_points.astype(np.float32).reshape(-1, 1, 2).copy(), (w, w), (-1, -1),
                                 (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)).reshape(-1, 2)
            alt = Detection(d.ids, c.astype(np.float64), d.object_points, d.markers)
            try:
                rms = board_pose(alt, intr)[1]
            except (ValueError, cv2.error):
                continue
            if rms < RESELECT_GAIN * best_rms:
                best_rms, out[i], chosen[i] = rms, alt, w
    return out, chosen


def drop_outlier_corners(detections: list[Detection | None], intr: Intrinsics, *, k: float = 5.0,
                         floor_px: float = 0.1, min_keep: int = 6) -> tuple[list[Detection | None], list[int]]:
    """Drop corners that their own view's board pose does not explain.

    Every view's pose by PnP on its corners; the corner noise sigma is pooled over all views
    (1.4826 x the median absolute residual per coordinate), and a corner whose residual is above
    max(k x sigma, floor_px) px is dropped, the pose refitted on the rest and the test repeated
    once. (The sub-pixel refinement of a small, foreshortened square can lock onto a marker edge:
    up to 1 px off while the other corners are good to 0.03 px.) A view keeps at least
    ``min_keep`` corners (else it is left as it is for the sample checks to judge).
    Returns (detections, corners dropped per view)."""
    out = list(detections)
    dropped = [0] * len(out)
    keep = [None if d is None or d.count < 4 else np.ones(d.count, bool) for d in out]
    for _pass in range(2):
        res = {}
        for i, d in enumerate(detections):
            if keep[i] is None or keep[i].sum() < 4:
                continue
            sub = Detection(d.ids[keep[i]], d.image_points[keep[i]], d.object_points[keep[i]], d.markers)
            try:
                T, _rms = board_pose(sub, intr)
            except (ValueError, cv2.error):
                continue
            K, D = _K_D(intr)
            pr, _ = cv2.projectPoints(d.object_points.astype(np.float64), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, D)
            res[i] = pr.reshape(-1, 2) - d.image_points
        if not res:
            break
        inl = np.concatenate([np.abs(r[keep[i]]).ravel() for i, r in res.items()])
        sigma = 1.4826 * float(np.median(inl))
        thr = max(k * sigma, floor_px)
        for i, r in res.items():
            ok = np.linalg.norm(r, axis=1) <= thr
            keep[i] = ok if ok.sum() >= min_keep else np.ones(len(ok), bool)
    for i, d in enumerate(detections):
        if keep[i] is not None and not keep[i].all():
            out[i] = Detection(d.ids[keep[i]], d.image_points[keep[i]], d.object_points[keep[i]], d.markers)
            dropped[i] = int((~keep[i]).sum())
    return out, dropped


def edge_width_px(gray: np.ndarray, det: Detection) -> float | None:
    """Blur measure: the width (px) of the board's black/white edges, from the intensity step
    divided by the steepest gradient, taken across x and across y; the wider of the two (a motion
    blur widens edges along its direction only). About 1-2 px for a sharp image."""
    pts = det.image_points.astype(np.float32)
    if len(pts) < 4:
        return None
    hull = cv2.convexHull(pts)
    mask = np.zeros(gray.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull.astype(np.int32), 1)
    ys, xs = np.nonzero(mask)
    if len(xs) < 100:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    g = gray[y0:y1, x0:x1].astype(np.float32)
    m = mask[y0:y1, x0:x1].astype(bool)
    vals = g[m]
    step = float(np.percentile(vals, 95) - np.percentile(vals, 5))
    if step < 10:
        return None
    gy, gx = np.gradient(g)
    widths = []
    for gr in (np.abs(gx)[m], np.abs(gy)[m]):
        peak = float(np.percentile(gr, 99.5))
        widths.append(step / max(peak, 1e-6))
    return float(max(widths))


def observe(image: np.ndarray, det: Detection | None, intr: Intrinsics, spec: BoardSpec,
            limits: QualityLimits | None = None) -> BoardObservation | None:
    """Board pose of one image with the checks applied; ``reasons`` lists why a sample is bad
    (empty = good). None when the board was not found at all."""
    limits = limits or QualityLimits()
    if det is None:
        return None
    reasons = []
    if det.count < max(limits.min_corners, 4):
        reasons.append(f"too few corners ({det.count} < {max(limits.min_corners, 4)})")
        if det.count < 4:
            return BoardObservation(det, np.eye(4), float("nan"), float("nan"), None, reasons)
    try:
        T, rms = board_pose(det, intr)
    except (ValueError, cv2.error) as e:           # the sample is bad, not the dataset
        reasons.append(f"no board pose from its corners ({e})")
        return BoardObservation(det, np.eye(4), float("nan"), float("nan"), None, reasons)
    # angle between the board normal and the line of sight to the board centre
    c = T[:3, :3] @ spec.center() + T[:3, 3]
    cosang = abs(float(T[:3, 2] @ c) / max(np.linalg.norm(c), 1e-9))
    ang = float(np.degrees(np.arccos(min(1.0, cosang))))
    ew = edge_width_px(to_gray(image), det)
    if det.count >= 4:
        pts = det.image_points
        span = np.ptp(pts, axis=0)
        if np.linalg.matrix_rank(np.c_[pts - pts.mean(0)], tol=1.0) < 2 or min(span) < 2:
            reasons.append("corners are collinear")
    if rms > limits.max_reprojection_px:
        reasons.append(f"high reprojection error ({rms:.2f} px > {limits.max_reprojection_px} px)")
    if ang > limits.max_view_angle_deg:
        reasons.append(f"board nearly edge-on ({ang:.1f} deg > {limits.max_view_angle_deg} deg)")
    if ew is not None and ew > limits.max_edge_width_px:
        reasons.append(f"motion blur (edge width {ew:.1f} px > {limits.max_edge_width_px} px)")
    return BoardObservation(det, T, rms, ang, ew, reasons)
