"""Cramer-Rao bound of hand-eye calibration under the joint model (corner noise + robot pose noise).

The unknowns are X, Y, the true robot poses (6 per sample) and optionally the intrinsics; the
measurements are the corners (pixel_sigma px per coordinate) and the reported robot poses
(robot_sigma_mm / robot_sigma_deg per axis, rotation as a left perturbation in the base frame,
position additive, as calibration.synthetic draws them). The Fisher information is J^T J of the
sigma-scaled residuals of calibration.refine.ChainModel at the truth; its inverse bounds the
covariance of every unbiased estimator.
"""
from __future__ import annotations

import numpy as np

from cellctl.frame import Intrinsics

from .refine import ChainModel


def cramer_rao(object_points: list[np.ndarray], T_base_tool: list[np.ndarray], mode: str, X: np.ndarray,
               Y: np.ndarray, intr: Intrinsics, *, pixel_sigma: float, robot_sigma_mm: float,
               robot_sigma_deg: float, with_intrinsics: bool = False) -> np.ndarray:
    """Lower bound on the covariance of [rotation of X (rad, left perturbation), translation of X (m),
    rotation of Y (rad), translation of Y (m)] (12 x 12).

    object_points[i]: the board corners (m) seen in sample i; T_base_tool[i]: the TRUE robot pose;
    X, Y: the true transforms; pixel_sigma: corner noise (px, per coordinate); with_intrinsics:
    the intrinsics are unknowns too (calibrated from the same images)."""
    dummy = [np.zeros((len(o), 2)) for o in object_points]
    mdl = ChainModel(object_points, dummy, T_base_tool, mode, X, Y, intr, refine_intrinsics=with_intrinsics,
                     robot_sigma_mm=robot_sigma_mm, robot_sigma_deg=robot_sigma_deg)
    J = mdl.jac(np.zeros(mdl.size), pixel_sigma)
    cov = np.linalg.inv(J.T @ J)
    return cov[:12, :12]


def expected_norm(cov3: np.ndarray, draws: int = 200_000, seed: int = 0) -> float:
    """E|e| for e ~ N(0, cov3) (same unit as sqrt(cov3)), by sampling."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(cov3 + 1e-30 * np.eye(len(cov3)))
    return float(np.mean(np.linalg.norm(rng.standard_normal((draws, len(cov3))) @ L.T, axis=1)))
