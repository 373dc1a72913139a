"""UR10 / UR10e kinematics: every inverse solution maps back to the pose it was computed for."""
import numpy as np
import pytest

from cellctl.drivers.sim import ur_kinematics as K


@pytest.mark.parametrize("name", ["ur10", "ur10e"])
def test_fk_of_every_ik_solution_is_the_target(name):
    m = K.model(name)
    rng = np.random.default_rng(7)
    n_eight = 0
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = K.fk(m, q)
        sols = K.ik(m, T)
        assert sols, "a pose produced by FK must be reachable"
        n_eight += len(sols) == 8
        for s in sols:
            np.testing.assert_allclose(K.fk(m, s), T, atol=1e-8)
        # the generating configuration is among the solutions (up to 2 pi)
        d = [np.max(np.abs(np.angle(np.exp(1j * (s - q))))) for s in sols]
        assert min(d) < 1e-6
    assert n_eight > 150      # generic poses have all 8 solutions


def test_dh_parameters_fix_the_reach():
    m = K.model("ur10")
    # arm stretched straight out: x = a2 + a3, z = d1 - d5, y = d4 + d6 (standard UR zero pose)
    T = K.fk(m, np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [m.a2 + m.a3, -(m.d4 + m.d6), m.d1 - m.d5], atol=1e-12)
    far = np.eye(4)
    far[:3, 3] = [2.0, 0.0, 0.3]
    assert K.ik(m, far) == []


def test_nearest_solution_respects_reference_and_limits():
    m = K.model("ur10e")
    q = np.array([3.0, -1.2, 1.4, -1.8, -1.57, 0.4])
    got = K.ik_near(m, K.fk(m, q), q + 0.01)
    np.testing.assert_allclose(got, q, atol=1e-8)
