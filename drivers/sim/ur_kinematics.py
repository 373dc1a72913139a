"""UR arm kinematics (standard DH): forward and closed-form inverse for UR10 / UR10e (and UR3/UR5 families).

Frames: the base frame as the controller reports poses (z up), the flange (tool0) frame at the end of
link 6. Units: metres and radians. ``fk(q)`` returns T_base_flange; ``ik(T_base_flange)`` returns up to
eight joint solutions, each wrapped to [-pi, pi] (joint 6 is a multiple of 2 pi away from any other
equivalent value, which the caller may pick with ``nearest``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class URModel:
    """DH parameters (m) and joint limits of one UR arm type."""

    name: str
    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    max_joint_speed: tuple[float, ...]        # rad/s per joint
    max_joint_accel: float = 15.0             # rad/s^2, every joint
    joint_min: float = -2 * math.pi
    joint_max: float = 2 * math.pi
    reach: float = 1.3                        # m, nominal

    @property
    def a(self) -> np.ndarray:
        return np.array([0.0, self.a2, self.a3, 0.0, 0.0, 0.0])

    @property
    def d(self) -> np.ndarray:
        return np.array([self.d1, 0.0, 0.0, self.d4, self.d5, self.d6])


_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
_R120, _R180 = math.radians(120), math.radians(180)

MODELS: dict[str, URModel] = {
    "ur10": URModel("ur10", 0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922,
                    (_R120, _R120, _R180, _R180, _R180, _R180), reach=1.3),
    "ur10e": URModel("ur10e", 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655,
                     (_R120, _R120, _R180, _R180, _R180, _R180), reach=1.3),
    "ur5": URModel("ur5", 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823,
                   (_R180,) * 6, reach=0.85),
    "ur5e": URModel("ur5e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996,
                    (_R180,) * 6, reach=0.85),
    "ur3": URModel("ur3", 0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819,
                   (_R180, _R180, _R180, 2 * _R180, 2 * _R180, 2 * _R180), reach=0.5),
    "ur3e": URModel("ur3e", 0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921,
                    (_R180, _R180, _R180, 2 * _R180, 2 * _R180, 2 * _R180), reach=0.5),
}


def model(name: str) -> URModel:
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown UR model {name!r}; known: {', '.join(sorted(MODELS))}") from None


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def fk(m: URModel, q) -> np.ndarray:
    """T_base_flange (4x4) for joint positions q (6, rad)."""
    T = np.eye(4)
    a, d = m.a, m.d
    for i in range(6):
        T = T @ _dh(float(q[i]), d[i], a[i], _ALPHA[i])
    return T


def _wrap(x: float) -> float:
    return (x + math.pi) % (2 * math.pi) - math.pi


def ik(m: URModel, T_base_flange, *, eps: float = 1e-9) -> list[np.ndarray]:
    """All closed-form solutions (up to 8) for a flange pose; empty when out of reach.

    At wrist singularities (sin q5 ~ 0) q6 is free and set to 0."""
    T = np.asarray(T_base_flange, dtype=float)
    a, d = m.a, m.d
    sols: list[np.ndarray] = []
    # wrist centre (origin of frame 5)
    p05 = T @ np.array([0.0, 0.0, -d[5], 1.0])
    r = math.hypot(p05[0], p05[1])
    if r < abs(d[3]) - eps:
        return []
    psi = math.atan2(p05[1], p05[0])
    phi = math.acos(max(-1.0, min(1.0, d[3] / r))) if r > eps else 0.0
    for s1 in (1, -1):
        q1 = psi + s1 * phi + math.pi / 2
        c1, sn1 = math.cos(q1), math.sin(q1)
        c5 = (T[0, 3] * sn1 - T[1, 3] * c1 - d[3]) / d[5]
        if abs(c5) > 1 + 1e-9:
            continue
        c5 = max(-1.0, min(1.0, c5))
        for s5 in (1, -1):
            q5 = s5 * math.acos(c5)
            sn5 = math.sin(q5)
            if abs(sn5) < 1e-10:
                q6 = 0.0
            else:
                q6 = math.atan2((-T[0, 1] * sn1 + T[1, 1] * c1) / sn5, (T[0, 0] * sn1 - T[1, 0] * c1) / sn5)
            T01 = _dh(q1, d[0], a[0], _ALPHA[0])
            T45 = _dh(q5, d[4], a[4], _ALPHA[4])
            T56 = _dh(q6, d[5], a[5], _ALPHA[5])
            T14 = np.linalg.inv(T01) @ T @ np.linalg.inv(T45 @ T56)
            p13 = T14 @ np.array([0.0, -d[3], 0.0, 1.0])
            n2 = p13[0] ** 2 + p13[1] ** 2
            c3 = (n2 - a[1] ** 2 - a[2] ** 2) / (2 * a[1] * a[2])
            if abs(c3) > 1 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            for s3 in (1, -1):
                q3 = s3 * math.acos(c3)
                q2 = -math.atan2(p13[1], -p13[0]) + math.asin(max(-1.0, min(1.0, a[2] * math.sin(q3) / math.sqrt(n2))))
                T12 = _dh(q2, d[1], a[1], _ALPHA[1])
                T23 = _dh(q3, d[2], a[2], _ALPHA[2])
                T34 = np.linalg.inv(T12 @ T23) @ T14
                q4 = math.atan2(T34[1, 0], T34[0, 0])
                sols.append(np.array([_wrap(v) for v in (q1, q2, q3, q4, q5, q6)]))
    return sols


def within_limits(m: URModel, q) -> bool:
    q = np.asarray(q, dtype=float)
    return bool(np.all(q >= m.joint_min - 1e-9) and np.all(q <= m.joint_max + 1e-9))


def nearest(m: URModel, sols: list[np.ndarray], q_ref) -> np.ndarray | None:
    """The solution closest to q_ref (joint space), each joint shifted by 2 pi where that brings it
    closer while staying inside the joint limits. None when no solution is within limits."""
    q_ref = np.asarray(q_ref, dtype=float)
    best, best_d = None, math.inf
    for q in sols:
        q = q.copy()
        for i in range(6):
            k = round((q_ref[i] - q[i]) / (2 * math.pi))
            cand = q[i] + 2 * math.pi * k
            if m.joint_min <= cand <= m.joint_max:
                q[i] = cand
        if not within_limits(m, q):
            continue
        dist = float(np.max(np.abs(q - q_ref)))
        if dist < best_d:
            best, best_d = q, dist
    return best


def ik_near(m: URModel, T_base_flange, q_ref) -> np.ndarray | None:
    """The inverse-kinematics solution nearest to q_ref, or None when unreachable."""
    return nearest(m, ik(m, T_base_flange), q_ref)
