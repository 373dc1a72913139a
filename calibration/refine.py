"""Joint nonlinear hand-eye refinement over all corner reprojections (Levenberg-Marquardt, Huber loss).

Model, for sample i with robot motion M_i and corner P_j (board frame):
    T_cam_target_i = X^-1 @ M_i @ Y,   pixel_ij = project(K, dist, T_cam_target_i @ P_j)
eye-in-hand: X = T_tool_camera, Y = T_base_target, M_i = T_base_tool_i^-1;
eye-to-hand: X = T_base_camera, Y = T_tool_target, M_i = T_base_tool_i.
Unknowns: X and Y (rotation as a left perturbation, translation in metres), optionally the
intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3), and a small correction of every reported robot
pose held by a prior of the robot's accuracy. A robust (Huber) loss limits the pull of bad
corners. The uncertainty is a covariance from the Jacobian, clustered by sample so that errors
shared by all corners of one view (robot pose error) are counted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.frame import Intrinsics


def project(P_cam: np.ndarray, k: np.ndarray) -> np.ndarray:
    """OpenCV pinhole + Brown-Conrady projection. P_cam N x 3 (m), k = [fx, fy, cx, cy, k1, k2, p1, p2, k3]."""
    z = P_cam[:, 2]
    x, y = P_cam[:, 0] / z, P_cam[:, 1] / z
    r2 = x * x + y * y
    radial = 1 + k[4] * r2 + k[5] * r2 * r2 + k[8] * r2 * r2 * r2
    xd = x * radial + 2 * k[6] * x * y + k[7] * (r2 + 2 * x * x)
    yd = y * radial + k[6] * (r2 + 2 * y * y) + 2 * k[7] * x * y
    return np.stack([k[0] * xd + k[2], k[1] * yd + k[3]], axis=1)


def intr_vector(intr: Intrinsics) -> np.ndarray:
    d = list(intr.dist or ()) + [0.0] * 5
    return np.array([intr.fx, intr.fy, intr.cx, intr.cy, *d[:5]], dtype=float)


def _apply(T0: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix() @ T0[:3, :3]
    T[:3, 3] = T0[:3, 3] + p[3:6]
    return T


class ChainModel:
    """The joint model of refine_handeye: corner reprojections of the chain X^-1 M_i Y and the
    robot-pose prior, as functions of the parameter vector p = [X (6), Y (6), intrinsics (9 when
    refined, scaled), robot corrections (6 per sample, in units of their sigma)].

    Rotations are left perturbations (rotation vector, rad) and translations additive (m), of X, Y
    and of every reported robot pose in the base frame, the way repeatability noise acts on the
    reported T_base_tool. ``reproj(p)`` gives the pixel residuals (px), ``jac(p, sig)`` the Jacobian
    of [reproj / sig, prior] by grouped central differences."""

    def __init__(self, object_points, image_points, T_base_tool, mode: str, X0: np.ndarray, Y0: np.ndarray,
                 intr: Intrinsics, *, refine_intrinsics: bool = False, robot_sigma_mm: float = 0.1,
                 robot_sigma_deg: float = 0.01, fixed_intrinsics: tuple[int, ...] = ()):
        n = self.n = len(T_base_tool)
        self.P = np.concatenate([np.asarray(o, float) for o in object_points])
        self.uv = np.concatenate([np.asarray(u, float) for u in image_points])
        self.idx = np.concatenate([np.full(len(o), i) for i, o in enumerate(object_points)])
        self.TR = np.stack([np.asarray(T, float)[:3, :3] for T in T_base_tool])
        self.Tt = np.stack([np.asarray(T, float)[:3, 3] for T in T_base_tool])
        self.eye_in_hand = mode == "eye-in-hand"
        self.X0, self.Y0 = np.asarray(X0, float), np.asarray(Y0, float)
        self.k0 = intr_vector(intr)
        k0 = self.k0
        self.k_scale = np.array([k0[0], k0[1], k0[0], k0[1], 1, 1, 1, 1, 1], dtype=float) * np.array([1e-3] * 4 + [1] * 5)
        self.k_free = np.array([j for j in range(9) if j not in fixed_intrinsics] if refine_intrinsics else [], int)
        self.nk = len(self.k_free)
        self.o_rob = 12 + self.nk
        sr, st = np.radians(robot_sigma_deg), robot_sigma_mm / 1000.0
        self.prior_scale = np.tile(np.r_[[sr] * 3, [st] * 3], n)
        self.rows = np.repeat(self.idx, 2)
        self.m_r = 2 * len(self.P)
        self.size = self.o_rob + 6 * n

    def unpack(self, p):
        """(X, Y, intrinsics vector, robot corrections n x 6 [rad, m]) of a parameter vector."""
        X = _apply(self.X0, p[0:6])
        Y = _apply(self.Y0, p[6:12])
        k = self.k0.copy()
        k[self.k_free] += p[12:12 + self.nk] * self.k_scale[self.k_free]
        d = p[self.o_rob:].reshape(self.n, 6) * self.prior_scale.reshape(self.n, 6)
        return X, Y, k, d

    def reproj(self, p):
        """Predicted minus observed corner pixels (px), flattened."""
        X, Y, k, d = self.unpack(p)
        Xi = np.linalg.inv(X)
        R = Rotation.from_rotvec(d[:, :3]).as_matrix() @ self.TR        # corrected robot poses
        t = self.Tt + d[:, 3:]
        if self.eye_in_hand:                                             # M = T_base_tool^-1
            MR = np.transpose(R, (0, 2, 1))
            Mt = -np.einsum("nij,nj->ni", MR, t)
        else:
            MR, Mt = R, t
        idx = self.idx
        pY = self.P @ Y[:3, :3].T + Y[:3, 3]
        pB = np.einsum("nij,nj->ni", MR[idx], pY) + Mt[idx]
        pC = pB @ Xi[:3, :3].T + Xi[:3, 3]
        return (project(pC, k) - self.uv).ravel()

    def residuals(self, p, sig):
        """[pixel residuals / sig, robot prior residuals]."""
        return np.concatenate([self.reproj(p) / sig, p[self.o_rob:]])

    def jac(self, p, sig):
        """Jacobian of residuals(p, sig). The robot corrections of different samples touch
        disjoint corners, so column j of every sample is perturbed at once; prior rows are the identity."""
        n, o_rob, m_r, h = self.n, self.o_rob, self.m_r, 1e-6
        J = np.zeros((m_r + 6 * n, len(p)))
        for j in range(o_rob):
            dp = np.zeros_like(p)
            dp[j] = h
            J[:m_r, j] = (self.reproj(p + dp) - self.reproj(p - dp)) / (2 * h * sig)
        for j in range(6):
            dp = np.zeros_like(p)
            dp[o_rob + j::6] = h
            diff = (self.reproj(p + dp) - self.reproj(p - dp)) / (2 * h * sig)
            J[np.arange(m_r), o_rob + 6 * self.rows + j] = diff
        J[m_r:, o_rob:] = np.eye(6 * n)
        return J


@dataclass
class RefineResult:
    X: np.ndarray
    Y: np.ndarray
    intrinsics: Intrinsics
    per_sample_rms_px: np.ndarray
    rms_px: float
    cov: np.ndarray            # covariance of [rot X (rad), t X (m), rot Y, t Y, (intrinsics)]
    iterations: int

    def sigma_X(self) -> tuple[np.ndarray, np.ndarray]:
        """1-sigma of X: (rotation about the parent frame's x, y, z in degrees, translation in mm)."""
        s = np.sqrt(np.clip(np.diag(self.cov)[:6], 0, None))
        return np.degrees(s[:3]), s[3:6] * 1000.0

    def sigma_Y(self) -> tuple[np.ndarray, np.ndarray]:
        s = np.sqrt(np.clip(np.diag(self.cov)[6:12], 0, None))
        return np.degrees(s[:3]), s[3:6] * 1000.0


def refine_handeye(object_points: list[np.ndarray], image_points: list[np.ndarray], T_base_tool: list[np.ndarray],
                   mode: str, X0: np.ndarray, Y0: np.ndarray, intr: Intrinsics, *, refine_intrinsics: bool = False,
                   robot_sigma_mm: float = 0.1, robot_sigma_deg: float = 0.01,
                   pixel_sigma: float | None = None, huber: float = 2.5,
                   fixed_intrinsics: tuple[int, ...] = ()) -> RefineResult:
    """Refine X and Y (and optionally the intrinsics) by minimising all corner reprojection errors.

    object_points[i]: N_i x 3 board corners (m); image_points[i]: N_i x 2 observed pixels;
    T_base_tool[i]: reported robot pose of sample i; mode: "eye-in-hand" | "eye-to-hand";
    X0, Y0: initial guesses. Each sample also gets a small correction of its robot pose, held to
    robot_sigma_mm / robot_sigma_deg (1 sigma per axis) by a prior, so robot pose errors are not
    forced into X and Y. pixel_sigma: corner noise in px (estimated from the data when None).
    huber: Huber threshold in sigmas. fixed_intrinsics: indices into [fx, fy, cx, cy, k1, k2, p1,
    p2, k3] held at their given values when the intrinsics are refined (e.g. (8,): k3).
    """
    mdl = ChainModel(object_points, image_points, T_base_tool, mode, X0, Y0, intr,
                     refine_intrinsics=refine_intrinsics, robot_sigma_mm=robot_sigma_mm,
                     robot_sigma_deg=robot_sigma_deg, fixed_intrinsics=fixed_intrinsics)
    n, o_rob, idx, rows = mdl.n, mdl.o_rob, mdl.idx, mdl.rows
    reproj, residuals, jac, unpack = mdl.reproj, mdl.residuals, mdl.jac, mdl.unpack

    p = np.zeros(o_rob + 6 * n)
    sig = pixel_sigma or 0.3
    for _pass in range(1 if pixel_sigma else 2):
        p, _it = _lm_huber(lambda q, s_=sig: residuals(q, s_), lambda q, s_=sig: jac(q, s_), p, huber, iters=30)
        if pixel_sigma is None:
            e = np.abs(reproj(p))
            sig = max(1.4826 * float(np.median(e)), 0.02)
    p, iters = _lm_huber(lambda q: residuals(q, sig), lambda q: jac(q, sig), p, huber, iters=50)
    X, Y, k, _d = unpack(p)
    p_nominal = p.copy()
    p_nominal[o_rob:] = 0.0                       # residuals at the reported robot poses
    r_px = reproj(p_nominal)
    e2 = (r_px.reshape(-1, 2) ** 2).sum(1)
    per = np.array([np.sqrt(e2[idx == i].mean()) for i in range(n)])

    # covariance: Huber-weighted Gauss-Newton; the larger of the classic and the sample-clustered
    # (sandwich) variance on the diagonal
    r = residuals(p, sig)
    J = jac(p, sig)
    a = np.abs(r)
    w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
    Jw = J * np.sqrt(w)[:, None]
    rw = r * np.sqrt(w)
    H = Jw.T @ Jw
    Hinv = np.linalg.pinv(H)
    npar = len(p)
    s2 = max(float(rw @ rw) / max(len(r) - npar, 1), 1.0)
    cov_classic = s2 * Hinv
    rows_all = np.r_[rows, np.repeat(np.arange(n), 6)]
    meat = np.zeros_like(H)
    for i in range(n):
        g = Jw[rows_all == i].T @ rw[rows_all == i]
        meat += np.outer(g, g)
    cov_cluster = Hinv @ meat @ Hinv * (n / max(n - 1, 1))
    q = o_rob
    cov = cov_cluster[:q, :q].copy()
    np.fill_diagonal(cov, np.maximum(np.diag(cov_classic)[:q], np.diag(cov_cluster)[:q]))
    kk = [float(v) for v in k]
    intr_out = Intrinsics(intr.width, intr.height, kk[0], kk[1], kk[2], kk[3], tuple(kk[4:9]))
    return RefineResult(X, Y, intr_out, per, float(np.sqrt(e2.mean())), cov, iters)


def _huber_cost(r: np.ndarray, h: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= h, 0.5 * a * a, h * a - 0.5 * h * h)))


def _lm_huber(fun, jac, p: np.ndarray, h: float, *, iters: int = 50, tol: float = 1e-12) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt with iteratively reweighted Huber weights (small dense problems:
    the normal equations are solved directly). Returns (parameters, iterations)."""
    r = fun(p)
    c = _huber_cost(r, h)
    lam = 1e-3
    it = 0
    for it in range(1, iters + 1):
        J = jac(p)
        a = np.abs(r)
        w = np.where(a <= h, 1.0, h / np.maximum(a, 1e-12))
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        d = np.diag(A).copy() + 1e-12
        improved = False
        while lam < 1e10:
            try:
                dx = np.linalg.solve(A + lam * np.diag(d), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r_new = fun(p + dx)
            c_new = _huber_cost(r_new, h)
            if c_new < c:
                improved = True
                p, r = p + dx, r_new
                done = (c - c_new) <= tol * max(c, 1e-300) or np.linalg.norm(dx) <= 1e-12 * (1 + np.linalg.norm(p))
                c = c_new
                lam = max(lam / 3, 1e-9)
                break
            lam *= 4
        if not improved or done:
            break
    return p, it
