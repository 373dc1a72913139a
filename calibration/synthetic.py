"""Synthetic hand-eye datasets with known truth: photographic board images (rendered through a
distorted camera with blur, noise and uneven lighting) and robot poses with repeatability noise.
Used by the tests and bench/handeye.py.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.drivers.sim.board import add_photographic_effects, render_board_intensity
from cellctl.frame import Intrinsics
from cellctl.geometry import inv_T, make_T

from .dataset import write_board, write_intrinsics, write_sample
from .plan import board_views
from .refine import intr_vector, project
from .targets import BoardSpec

DEFAULT_BOARD = BoardSpec("charuco", 9, 6, 0.04, 0.03, "DICT_5X5_100")
DEFAULT_INTRINSICS = Intrinsics(1280, 960, 1150.0, 1148.0, 645.0, 478.0, (-0.12, 0.09, 0.0006, -0.0004, -0.02))


@dataclass
class SyntheticTruth:
    mode: str
    X: np.ndarray                 # T_tool_camera (eye-in-hand) or T_base_camera (eye-to-hand)
    Y: np.ndarray                 # T_base_target or T_tool_target
    intrinsics: Intrinsics
    names: list[str] = field(default_factory=list)
    T_base_tool: list[np.ndarray] = field(default_factory=list)   # true (not the reported) robot poses
    partial: list[str] = field(default_factory=list)              # samples whose board runs off the image


def _partial_view(V: np.ndarray, board: BoardSpec, intr: Intrinsics, rng) -> np.ndarray:
    """Shift the camera sideways (in its own frame, towards a random direction) until only 45-85 %
    of the board's inner corners project inside the image. V: T_target_camera."""
    P = board.corner_points()
    k = intr_vector(intr)
    keep = rng.uniform(0.45, 0.85)
    a = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(a), np.sin(a), 0.0])
    z = float(np.linalg.norm(V[:3, 3] - board.center()))

    def moved(step: float) -> np.ndarray:
        out = V.copy()
        out[:3, 3] = V[:3, 3] + V[:3, :3] @ (direction * step)
        return out

    def visible(step: float) -> float:
        Tc = inv_T(moved(step))
        uv = project(P @ Tc[:3, :3].T + Tc[:3, 3], k)
        return float(np.mean((uv[:, 0] >= 10) & (uv[:, 0] < intr.width - 10) & (uv[:, 1] >= 10) & (uv[:, 1] < intr.height - 10)))

    lo, hi = 0.0, z                            # camera shift in metres; visible(z) is 0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if visible(mid) > keep else (lo, mid)
    return moved(lo)


def _noisy(T: np.ndarray, rng, trans_m: float, rot_rad: float) -> np.ndarray:
    dR = Rotation.from_rotvec(rng.normal(0, rot_rad, 3)).as_matrix()
    return make_T(dR @ T[:3, :3], T[:3, 3] + rng.normal(0, trans_m, 3))


def truth_transforms(mode: str, rng) -> tuple[np.ndarray, np.ndarray]:
    """The true (X, Y) of the synthetic set-ups: eye-in-hand (T_tool_camera, T_base_target),
    eye-to-hand (T_base_camera, T_tool_target); the fixed board's pose varies a little with rng."""
    rot = lambda rv: Rotation.from_rotvec(rv).as_matrix()
    if mode == "eye-in-hand":
        X = make_T(rot([0.02, -0.03, 1.57]), [0.045, -0.012, 0.065])
        Y = make_T(rot([np.pi, 0, 0.3]) @ rot(rng.normal(0, 0.05, 3)), [0.55, -0.12, 0.02])
    elif mode == "eye-to-hand":
        X = make_T(rot([np.pi - 0.35, 0.1, 0.2]), [0.65, 0.05, 1.15])
        Y = make_T(rot([0.03, 0.02, 0.4]), [0.01, -0.02, 0.09])
    else:
        raise ValueError(f"unknown mode {mode!r}")
    return X, Y


def projected_observations(mode: str, *, n: int = 15, seed: int = 0, board: BoardSpec = DEFAULT_BOARD,
                           intr: Intrinsics = DEFAULT_INTRINSICS, pixel_noise: float = 0.03,
                           robot_noise_mm: float = 0.1, robot_noise_deg: float = 0.01, distance=(0.45, 0.75),
                           max_tilt_deg: float = 35.0, partial_views: float = 0.3,
                           noise_seed: int | None = None) -> tuple[SyntheticTruth, list]:
    """The geometry of make_synthetic_dataset without images: corners by exact projection plus
    Gaussian noise (pixel_noise px per coordinate), those outside the image dropped.
    noise_seed: when given, the pixel and robot noise come from their own stream seeded by it
    (same set-up and poses as ``seed``, a new noise draw: for Monte Carlo runs).
    Returns (truth, [(object_points N x 3, image_points N x 2, reported T_base_tool)] per sample)."""
    rng = np.random.default_rng(seed)
    X, Y = truth_transforms(mode, rng)
    if noise_seed is not None:
        rng = np.random.default_rng([seed, 2, noise_seed])
    k = intr_vector(intr)
    P = board.corner_points()
    prng = np.random.default_rng([seed, 1])
    truth = SyntheticTruth(mode, X, Y, intr)
    out = []
    for i, V in enumerate(board_views(n, board.center(), distance=distance, max_tilt_deg=max_tilt_deg, seed=seed + 7)):
        if prng.uniform() < partial_views:
            V = _partial_view(V, board, intr, prng)
            truth.partial.append(f"s{i:02d}")
        T_base_tool = Y @ V @ inv_T(X) if mode == "eye-in-hand" else X @ inv_T(V) @ inv_T(Y)
        Tc = inv_T(V)
        uv = project(P @ Tc[:3, :3].T + Tc[:3, 3], k) + rng.normal(0, pixel_noise, (len(P), 2))
        vis = (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
        truth.names.append(f"s{i:02d}")
        truth.T_base_tool.append(T_base_tool)
        out.append((P[vis], uv[vis], _noisy(T_base_tool, rng, robot_noise_mm / 1000, np.radians(robot_noise_deg))))
    return truth, out


def make_synthetic_dataset(root: str | Path, mode: str, *, n: int = 15, seed: int = 0,
                           board: BoardSpec = DEFAULT_BOARD, intr: Intrinsics = DEFAULT_INTRINSICS,
                           write_intrinsics_file: bool = True, robot_noise_mm: float = 0.1,
                           robot_noise_deg: float = 0.01, photographic: bool = True, distance=(0.45, 0.75),
                           max_tilt_deg: float = 35.0, partial_views: float = 0.3,
                           bad_samples: dict[int, str] | None = None) -> SyntheticTruth:
    """Write a dataset in the project layout under ``root`` and return the truth.

    The reported robot poses carry robot_noise_mm / robot_noise_deg (1 sigma per axis) of
    repeatability noise. photographic: optical blur, sensor noise, uneven lighting and contrast
    spread. partial_views: fraction of the samples whose camera is shifted sideways until only
    45-85 % of the board's corners stay inside the image. bad_samples: sample index ->
    "blur" | "edge-on" | "no-board" to plant known bad samples.
    """
    rng = np.random.default_rng(seed)
    X, Y = truth_transforms(mode, rng)
    rot = lambda rv: Rotation.from_rotvec(rv).as_matrix()
    views = board_views(n, board.center(), distance=distance, max_tilt_deg=max_tilt_deg, seed=seed + 7)
    bad = bad_samples or {}
    spec = {**board.to_dict()}
    write_board(root, board)
    if write_intrinsics_file:
        write_intrinsics(root, intr)
    names, true_poses, partial = [], [], []
    prng = np.random.default_rng([seed, 1])         # own stream: the other draws do not depend on it
    for k, V in enumerate(views):
        if prng.uniform() < partial_views and k not in bad:
            V = _partial_view(V, board, intr, prng)
            partial.append(f"s{k:02d}")
        if bad.get(k) == "edge-on":
            V = V @ make_T(rot([np.radians(78), 0, 0]))
            V[:3, 3] = board.center() - V[:3, 2] * 0.55
        if mode == "eye-in-hand":
            T_base_cam = Y @ V
            T_base_tool = T_base_cam @ inv_T(X)
            T_base_board = Y
        else:
            T_base_cam = X
            T_cam_target = inv_T(V)
            T_base_tool = X @ T_cam_target @ inv_T(Y)
            T_base_board = T_base_tool @ Y
        img, _ = render_board_intensity(spec, T_base_board, T_base_cam, intr, background=int(rng.integers(40, 160)))
        if bad.get(k) == "no-board":
            img[:] = 100
        if photographic:
            img = add_photographic_effects(img, rng, blur_sigma_px=rng.uniform(0.5, 1.2), noise_sigma=rng.uniform(1, 3),
                                           lighting=rng.uniform(0.1, 0.5), contrast=rng.uniform(0.6, 1.0))
        if bad.get(k) == "blur":
            img = add_photographic_effects(img, rng, motion_blur_px=7, motion_angle_rad=0.4)
        reported = _noisy(T_base_tool, rng, robot_noise_mm / 1000, np.radians(robot_noise_deg))
        name = f"s{k:02d}"
        write_sample(root, name, img, reported)
        names.append(name)
        true_poses.append(T_base_tool)
    return SyntheticTruth(mode, X, Y, intr, names, true_poses, partial)


def transform_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error mm) between two transforms."""
    dR = T_est[:3, :3].T @ T_true[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(ang), float(1000 * np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
