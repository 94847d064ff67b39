import numpy as np
import pytest
import scipy.linalg

import hierlin as hl
from hierlin.engine.gains import LQR_RATIO_RANGE, closed_loop_matrix, resolve_gains
from tolerances import roundoff


def _riccati_tol(F):
    """The rounding of a gain F of a chain of length r from one Schur-method solve (SciPy's
    Riccati solve that made it, or the Lyapunov solve of :func:`_policy_cost`): ~25 n^3
    operations on the Hamiltonian of size n = 2 r, amplified by the condition of the closed
    loop's Lyapunov operator L = I (x) Acl^T + Acl^T (x) I (the sensitivity of both equations:
    Byers, "Numerical condition of the algebraic Riccati equation", 1985), for entries up to
    max|F|: roundoff(25 (2 r)^3, condition=cond(L), scale=max|F|) (r = 6, Q = diag(1..6), R = 2:
    cond 3.3e3, 1.7e-8; r = 2, Q = I: cond 6, 9e-13)."""
    F = np.asarray(F, dtype=float)
    r = len(F)
    Acl = closed_loop_matrix(F)
    L = np.kron(np.eye(r), Acl.T) + np.kron(Acl.T, np.eye(r))
    return roundoff(25 * (2 * r) ** 3, condition=float(np.linalg.cond(L)), scale=float(np.abs(F).max()))


def test_double_integrator_lqr_closed_form():
    # Q = I, R = 1: P solves the Riccati equation in closed form and F = -[1, sqrt(3)].
    F = hl.lqr_gain(2)
    np.testing.assert_allclose(F, [-1.0, -np.sqrt(3.0)], rtol=0, atol=_riccati_tol(F))


def test_table2_gains():
    np.testing.assert_allclose(hl.lqr_gain(2), [-1.0, -1.7], atol=0.05)
    F6 = hl.lqr_gain(6)
    np.testing.assert_allclose(F6, [-1.0, -4.4, -9.1, -11.4, -9.1, -4.4], atol=0.05)
    # CONVENTIONS.md gives three decimals
    np.testing.assert_allclose(F6, [-1, -4.381, -9.098, -11.408, -9.098, -4.381], atol=5e-4)


def _policy_cost(F, Q, R):
    """P_F with xi0^T P_F xi0 = integral of xi^T Q xi + R v^2 under v = F xi: the solution of
    the Lyapunov equation (A + B F)^T P + P (A + B F) + Q + R F^T F = 0 (no Riccati solver)."""
    Acl = closed_loop_matrix(F)
    return scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + R * np.outer(F, F)))


@pytest.mark.parametrize("r, Q, R", [(6, np.diag(np.arange(1.0, 7.0)), 2.0), (2, np.eye(2), 1.0),
                                     (4, np.diag([1.0, 0.0, 3.0, 0.5]), 0.1)])
def test_lqr_gain_is_optimal(r, Q, R):
    """Our F is the LQR gain, checked without SciPy's Riccati solver: (1) the cost-to-go P_F of
    the policy v = F xi (a Lyapunov equation) satisfies the optimality condition
    F = -B^T P_F / R, the fixed point of policy iteration; (2) every perturbation of F that
    keeps A + B F Hurwitz costs more, trace(P_F) (the cost averaged over unit initial states)."""
    A, B = hl.brunovsky(r)
    F = hl.lqr_gain(r, Q=Q, R=R)
    P = _policy_cost(F, Q, R)
    # F's own Riccati rounding and P_F's Lyapunov rounding (F is first-order exact: P_F is stationary there)
    np.testing.assert_allclose(F, -(B.T @ P).ravel() / R, rtol=0, atol=2 * _riccati_tol(F))
    J = np.trace(P)
    rng = np.random.default_rng(r)
    for eps in (1e-3, 1e-2, 1e-1):
        for _ in range(20):
            Fp = F + eps * rng.normal(size=r) * np.abs(F)
            if np.max(np.linalg.eigvals(closed_loop_matrix(Fp)).real) < 0:
                assert np.trace(_policy_cost(Fp, Q, R)) > J
    # a wrong gain (the LQR gain of other weights) fails the optimality condition
    Fw = hl.lqr_gain(r, Q=Q, R=2 * R)
    assert np.abs(Fw + (B.T @ _policy_cost(Fw, Q, R)).ravel() / R).max() > 1e-3


def test_pole_placement_places_poles():
    poles = [-1.0, -2.0, -3.0 + 1j, -3.0 - 1j]
    F = hl.pole_gain(poles)
    eig = np.sort_complex(np.linalg.eigvals(closed_loop_matrix(F)))
    # a backward-stable eigensolve (~25 n^3 operations) moves each eigenvalue by its condition
    # 1 / |(y, x)| (left and right eigenvectors) times the backward error eps ||A||: 4.6e-10 here
    M = closed_loop_matrix(F)
    _, left, right = scipy.linalg.eig(M, left=True, right=True)
    kappa = float(np.max(1.0 / np.abs(np.sum(left.conj() * right, axis=0))))
    eig_tol = roundoff(25 * len(F) ** 3, condition=kappa, scale=float(np.linalg.norm(M, 2)))
    np.testing.assert_allclose(eig, np.sort_complex(np.array(poles)), atol=eig_tol)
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


# (bad gain, message must contain): each raised a raw LinAlgError / ValueError / TypeError
# or a misleading message before
_DEG, _NAMES = (2, 6, 6, 2), ("h1", "h2", "h3", "h4")
BAD_GAINS = [
    ("poles-huge", lambda: hl.Poles([-1e200] * 2), r"poles must be at most 1e\+06 rad/s in magnitude"),
    ("poles-huge-row", lambda: hl.pole_gain([-1e200] * 2), r"poles must be at most 1e\+06 rad/s"),
    ("poles-str", lambda: hl.Poles(["a", "b"]), r"poles must be a nonempty list of numbers .*got \['a', 'b'\]"),
    ("poles-numeric-str", lambda: hl.Poles(["-1", "-2"]), r"poles must be a nonempty list of numbers"),
    ("poles-unstable", lambda: hl.Poles([1.0, -1.0]), r"poles must have negative real parts"),
    ("poles-nan", lambda: hl.Poles([np.nan, -1.0]), r"poles must be finite"),
    ("lqr-R-tiny", lambda: hl.LQR(R=1e-300), r"R = 1e-300 is out of range for Q .*\[1e-08, 1e\+08\].*only their ratio matters"),
    ("lqr-R-huge", lambda: hl.LQR(R=1e300), r"R = 1e\+300 is out of range"),
    ("lqr-R-huge-row", lambda: hl.lqr_gain(2, R=1e300), r"R = 1e\+300 is out of range"),
    ("lqr-Q-huge", lambda: hl.LQR(Q=[1e20, 1e20]), r"R = 1.0 is out of range for Q \(R / lambda_max\(Q\) = 1e-20\)"),
    ("lqr-R-str", lambda: hl.LQR(R="1"), r"R must be a positive number; got R = '1'"),
    ("lqr-Q-str", lambda: hl.LQR(Q="abc"), r"Q must be a symmetric positive semidefinite matrix of numbers"),
    ("lqr-Q-zero", lambda: hl.LQR(Q=np.zeros(2)), r"Q must be positive semidefinite and nonzero"),
    ("lqr-Q-shape", lambda: hl.lqr_gain(6, Q=np.eye(2)), r"Q must be 6x6 for a chain of length 6"),
    ("gains-int", lambda: resolve_gains(4, _DEG, _NAMES), r"gains must be None or a list with one entry per output \(4: h1, h2, h3, h4\).*got 4$"),
    ("gains-str", lambda: resolve_gains("lqr", _DEG, _NAMES), r"got the string 'lqr' \(for LQR on every chain, pass gains=None or \[hl.LQR\(\)\] \* 4\)"),
    ("gains-one-LQR", lambda: resolve_gains(hl.LQR(), _DEG, _NAMES), r"got a single LQR \(for every chain: \[LQR\(...\)\] \* 4\)"),
    ("gains-dict", lambda: resolve_gains({"h1": None}, _DEG, _NAMES), r"gains must be None or a list"),
    ("gain-entry-str", lambda: resolve_gains([None, "lqr", None, None], _DEG, _NAMES), r"gains\[1\] \(h2\): a gain is None .*got the string 'lqr' \(for LQR, pass None or hl.LQR\(\)\)"),
    ("gain-entry-poles", lambda: resolve_gains([hl.Poles([-1, -2, -3]), None, None, None], _DEG, _NAMES), r"gains\[0\] \(h1\): 3 poles given for a chain of length 2; give 2"),
]


@pytest.mark.parametrize("make, match", [c[1:] for c in BAD_GAINS], ids=[c[0] for c in BAD_GAINS])
def test_bad_gain_specs_are_refused(make, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        make()


def test_lqr_ratio_range_is_where_the_riccati_solve_is_accurate():
    """At both ends of the documented range the gain is still the optimum (the optimality
    condition of test_lqr_gain_is_optimal holds to 1e-6 relative)."""
    lo, hi = LQR_RATIO_RANGE
    for r in (2, 6):
        A, B = hl.brunovsky(r)
        for R in (lo, hi):
            F = hl.lqr_gain(r, R=R)
            P = _policy_cost(F, np.eye(r), R)
            np.testing.assert_allclose(F, -(B.T @ P).ravel() / R, rtol=1e-6)
    # the ratio, not R alone, is what counts: Q scaled with R gives the same gain
    # (the same Qn = I, Rn = 1 once lambda_max(1e6 I) = 1e6 exactly: measured equal; else two solves' rounding)
    F6 = hl.lqr_gain(6)
    np.testing.assert_allclose(hl.lqr_gain(6, Q=1e6 * np.eye(6), R=1e6), F6, rtol=0, atol=2 * _riccati_tol(F6))


def test_lqr_and_poles_are_validated_and_hashable():
    assert hl.LQR(Q=np.ones(3), R=2).Q == (1.0, 1.0, 1.0)
    assert hash(hl.LQR(Q=np.eye(2))) == hash(hl.LQR(Q=((1.0, 0.0), (0.0, 1.0))))
    assert hl.Poles([-1, -2 + 1j, -2 - 1j]).poles == (-1 + 0j, -2 + 1j, -2 - 1j)


@pytest.mark.parametrize("gains, match", [(4, "got 4"), ("lqr", "got the string 'lqr'")])
def test_controller_refuses_gains_that_are_not_a_list(gains, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(), gains=gains, backend="python")
