import numpy as np
import pytest

import hierlin as hl
from hierlin.engine.gains import closed_loop_matrix


def test_double_integrator_lqr_closed_form():
    # Q = I, R = 1: P solves the Riccati equation in closed form and F = -[1, sqrt(3)].
    np.testing.assert_allclose(hl.lqr_gain(2), [-1.0, -np.sqrt(3.0)], rtol=1e-12)


def test_table2_gains():
    np.testing.assert_allclose(hl.lqr_gain(2), [-1.0, -1.7], atol=0.05)
    F6 = hl.lqr_gain(6)
    np.testing.assert_allclose(F6, [-1.0, -4.4, -9.1, -11.4, -9.1, -4.4], atol=0.05)
    # CONVENTIONS.md gives three decimals
    np.testing.assert_allclose(F6, [-1, -4.381, -9.098, -11.408, -9.098, -4.381], atol=5e-4)


def test_lqr_satisfies_riccati():
    r = 6
    A, B = hl.brunovsky(r)
    Q = np.diag(np.arange(1.0, r + 1))
    F = hl.lqr_gain(r, Q=Q, R=2.0)
    import scipy.linalg

    P = scipy.linalg.solve_continuous_are(A, B, Q, np.array([[2.0]]))
    res = A.T @ P + P @ A - P @ B @ B.T @ P / 2.0 + Q
    assert np.abs(res).max() < 1e-9
    np.testing.assert_allclose(F, -(B.T @ P).ravel() / 2.0)


def test_pole_placement_places_poles():
    poles = [-1.0, -2.0, -3.0 + 1j, -3.0 - 1j]
    F = hl.pole_gain(poles)
    eig = np.sort_complex(np.linalg.eigvals(closed_loop_matrix(F)))
    np.testing.assert_allclose(eig, np.sort_complex(np.array(poles)), atol=1e-9)
    # repeated poles: (s + 2)^2 = s^2 + 4 s + 4
    np.testing.assert_allclose(hl.pole_gain([-2, -2]), [-4, -4])


def test_bad_gains_raise():
    with pytest.raises(hl.InvalidInputError, match="R must be"):
        hl.lqr_gain(2, R=0.0)
    with pytest.raises(hl.InvalidInputError, match="conjugate"):
        hl.pole_gain([-1 + 1j, -2])
    with pytest.raises(hl.InvalidInputError, match="Hurwitz"):
        hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(), gains=[[1.0, 1.0], None, None, None])
    with pytest.raises(hl.InvalidInputError, match="length 6"):
        hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(), gains=[None, [-1, -2], None, None])


def test_controller_accepts_every_gain_form():
    c = hl.HierarchicalController(
        hl.QuadLoad(), hl.Saddle(),
        gains=[hl.Poles([-2, -3]), hl.LQR(Q=np.ones(6), R=0.5), None, [-4.0, -4.0]])
    np.testing.assert_allclose(c.gains[0], [-6, -5])
    np.testing.assert_allclose(c.gains[1], hl.lqr_gain(6, np.eye(6), 0.5))
    np.testing.assert_allclose(c.gains[3], [-4, -4])
