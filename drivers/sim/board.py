"""Renders a ChArUco (or chessboard) calibration board into a simulated camera image.

The simulated world keeps the board in ``World.extra["board"]``, a JSON-able dict::

    {"type": "charuco", "squares_x": 7, "squares_y": 5, "square_length": 0.04,
     "marker_length": 0.03, "dictionary": "DICT_5X5_100",
     "T_base_board": 4x4}          # board fixed in the cell (eye-in-hand calibration), or
     "T_tool_board": 4x4}          # board carried by the tool (eye-to-hand calibration)

The board frame is OpenCV's CharucoBoard frame: origin at the outer corner of the first square,
x along the squares_x direction, y along squares_y, z into the board (away from the printed side);
the pattern is printed on the z = 0 plane and seen from the -z side. A white margin of
``margin`` (metres, default one square) surrounds the pattern.

Typical use by the fake camera::

    from cellctl.drivers.sim.board import board_pose_in_base, render_board_intensity
    spec = world.extra.get("board")
    if spec:
        T_base_board = board_pose_in_base(spec, T_base_tool)
        img, mask = render_board_intensity(spec, T_base_board, T_base_camera, intr)
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

_TEXTURE_PX_PER_SQUARE = 96


def _get(intr, key, default=None):
    if isinstance(intr, dict):
        return intr.get(key, default)
    return getattr(intr, key, default)


def _cv_dictionary(name: str):
    if not hasattr(cv2.aruco, name):
        raise ValueError(f"unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@lru_cache(maxsize=8)
def _texture(kind: str, nx: int, ny: int, sq: float, ml: float, dictionary: str, legacy: bool,
             margin: float) -> tuple[np.ndarray, float]:
    """Board texture (uint8, white margin included) and metres per texture pixel."""
    pps = _TEXTURE_PX_PER_SQUARE
    if kind == "charuco":
        board = cv2.aruco.CharucoBoard((nx, ny), sq, ml, _cv_dictionary(dictionary))
        if legacy:
            board.setLegacyPattern(True)
        pattern = board.generateImage((nx * pps, ny * pps), marginSize=0, borderBits=1)
    elif kind == "chessboard":
        yy, xx = np.indices((ny * pps, nx * pps))
        pattern = np.where(((xx // pps) + (yy // pps)) % 2 == 0, 0, 255).astype(np.uint8)
    else:
        raise ValueError(f"unknown board type {kind!r}")
    m_px = int(round(margin / sq * pps))
    tex = cv2.copyMakeBorder(pattern, m_px, m_px, m_px, m_px, cv2.BORDER_CONSTANT, value=255)
    return tex, sq / pps


@lru_cache(maxsize=4)
def _rays(w: int, h: int, s: int, K: tuple, dist: tuple) -> np.ndarray:
    """Unit-z viewing rays (camera frame) of s x s sub-pixel samples per pixel, (h*w*s*s) x 3."""
    K = np.asarray(K).reshape(3, 3)
    offs = (np.arange(s) + 0.5) / s - 0.5
    u = np.broadcast_to(np.arange(w)[None, :, None, None] + offs[None, None, None, :], (h, w, s, s)).reshape(-1)
    v = np.broadcast_to(np.arange(h)[:, None, None, None] + offs[None, None, :, None], (h, w, s, s)).reshape(-1)
    pix = np.stack([u, v], axis=1).astype(np.float64)
    if any(dist):
        ray = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, np.asarray(dist), None, None, None,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)).reshape(-1, 2)
    else:
        ray = (pix - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    d = np.concatenate([ray, np.ones((len(ray), 1))], axis=1)
    d.setflags(write=False)
    return d


def board_size(board_spec: dict) -> tuple[float, float, float]:
    """(width, height, margin) of the printed board in metres; width/height include the margin."""
    sq = float(board_spec["square_length"])
    margin = float(board_spec.get("margin", sq))
    return (board_spec["squares_x"] * sq + 2 * margin, board_spec["squares_y"] * sq + 2 * margin, margin)


def board_pose_in_base(board_spec: dict, T_base_tool: np.ndarray | None = None) -> np.ndarray:
    """T_base_board from the spec: ``T_base_board`` as is, or ``T_base_tool @ T_tool_board``."""
    if "T_base_board" in board_spec:
        return np.asarray(board_spec["T_base_board"], dtype=float)
    if "T_tool_board" in board_spec:
        if T_base_tool is None:
            raise ValueError("board is mounted on the tool: T_base_tool is needed")
        return np.asarray(T_base_tool, dtype=float) @ np.asarray(board_spec["T_tool_board"], dtype=float)
    raise ValueError("board spec needs T_base_board or T_tool_board")


def render_board_intensity(board_spec: dict, T_base_board: np.ndarray, T_base_camera: np.ndarray, intr,
                           *, background: int = 96, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Render the board as the camera sees it.

    board_spec: dict as in the module docstring (type, squares_x, squares_y, square_length,
    marker_length, dictionary; optional legacy_pattern, margin in metres).
    T_base_board, T_base_camera: 4x4 poses in the robot base frame (metres).
    intr: cellctl.frame.Intrinsics or a dict {width, height, fx, fy, cx, cy[, dist]}; ``dist``
    ([k1, k2, p1, p2, k3]) is applied exactly (every pixel's ray is undistorted and intersected
    with the board plane).
    Returns (uint8 image H x W, bool mask H x W of pixels on the board incl. its white margin).
    Pixels off the board get ``background``. Only the printed (-z) side is visible.
    """
    w, h = int(_get(intr, "width")), int(_get(intr, "height"))
    K = np.array([[_get(intr, "fx"), 0, _get(intr, "cx")], [0, _get(intr, "fy"), _get(intr, "cy")], [0, 0, 1.0]])
    dist = _get(intr, "dist")
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=float)
    kind = board_spec.get("type", "charuco")
    sq = float(board_spec["square_length"])
    ml = float(board_spec.get("marker_length", 0.7 * sq))
    W, H, margin = board_size(board_spec)
    tex, m_per_px = _texture(kind, int(board_spec["squares_x"]), int(board_spec["squares_y"]), sq, ml,
                             str(board_spec.get("dictionary", "DICT_6X6_250")),
                             bool(board_spec.get("legacy_pattern", False)), margin)
    T_cam_board = np.linalg.inv(np.asarray(T_base_camera, float)) @ np.asarray(T_base_board, float)
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    n = R[:, 2]                      # board normal (z) in the camera frame
    if n @ t <= 0:                   # camera behind the printed side
        return np.full((h, w), background, np.uint8), np.zeros((h, w), bool)

    s = max(1, int(supersample))
    d = _rays(w, h, s, tuple(K.ravel()), tuple(float(v) for v in dist))
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ t) / denom
    p_cam = d * lam[:, None]
    p_board = (p_cam - t) @ R             # R^T (p - t), row-wise
    ok = (lam > 0) & np.isfinite(lam)
    # texture coordinates (texel centres at integers); the texture starts at (-margin, -margin)
    tx = ((p_board[:, 0] + margin) / m_per_px - 0.5).astype(np.float32)
    ty = ((p_board[:, 1] + margin) / m_per_px - 0.5).astype(np.float32)
    inside = ok & (p_board[:, 0] >= -margin) & (p_board[:, 0] <= W - margin) & \
        (p_board[:, 1] >= -margin) & (p_board[:, 1] <= H - margin)
    tx[~inside] = -10.0
    ty[~inside] = -10.0
    # pre-blur the texture to the footprint of one sample (anti-aliasing of minified texels)
    foot = float(np.median(lam[inside])) / K[0, 0] / s / m_per_px if np.any(inside) else 1.0
    src = tex
    if foot > 1.5:
        sigma = 0.5 * foot
        src = cv2.GaussianBlur(tex, (0, 0), sigma)
    samp = cv2.remap(src.astype(np.float32), tx.reshape(h, -1), ty.reshape(h, -1), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float(background)).reshape(h, w, s * s)
    insd = inside.reshape(h, w, s * s)
    samp = np.where(insd, samp, float(background))
    img = np.clip(np.round(samp.mean(axis=2)), 0, 255).astype(np.uint8)
    mask = insd.mean(axis=2) >= 0.5
    return img, mask


def add_photographic_effects(img: np.ndarray, rng: np.random.Generator, *, blur_sigma_px: float = 0.0,
                             noise_sigma: float = 0.0, lighting: float = 0.0, contrast: float = 1.0,
                             motion_blur_px: float = 0.0, motion_angle_rad: float = 0.0) -> np.ndarray:
    """Optical blur (Gaussian sigma, px), linear motion blur (length px along an angle), uneven
    lighting (relative gain spread across the image, 0..1), contrast scale, and Gaussian sensor
    noise (grey levels). uint8 in, uint8 out."""
    f = img.astype(np.float32)
    h, w = f.shape
    if lighting > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        a = rng.uniform(0, 2 * np.pi)
        cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(w * w + h * h)
        ramp = ((xx - w / 2) * np.cos(a) + (yy - h / 2) * np.sin(a)) / max(w, h)
        gain = (1.0 - lighting * 1.5 * r2) * (1.0 + lighting * ramp)
        f = f * gain
    if contrast != 1.0:
        f = 128.0 + (f - 128.0) * contrast
    if blur_sigma_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), blur_sigma_px)
    if motion_blur_px > 1:
        n = int(np.ceil(motion_blur_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        for s in np.linspace(-motion_blur_px / 2, motion_blur_px / 2, 4 * n):
            x, y = c + s * np.cos(motion_angle_rad), c + s * np.sin(motion_angle_rad)
            k[int(round(y)), int(round(x))] += 1
        f = cv2.filter2D(f, -1, k / k.sum())
    if noise_sigma > 0:
        f = f + rng.normal(0, noise_sigma, f.shape).astype(np.float32)
    return np.clip(np.round(f), 0, 255).astype(np.uint8)


def board_mesh(board_spec: dict, T_base_board: np.ndarray, thickness: float = 0.005):
    """Open3D legacy triangle mesh of the board (a thin plate behind the printed face), for depth
    rendering; the printed face is the board's z = 0 plane."""
    import open3d as o3d

    W, H, margin = board_size(board_spec)
    m = o3d.geometry.TriangleMesh.create_box(W, H, thickness)
    m.translate([-margin, -margin, 0.0])
    m.transform(np.asarray(T_base_board, dtype=float))
    return m
