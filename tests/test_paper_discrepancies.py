"""The evidence of docs/paper-discrepancies.md rows 14-22 (issue #16 item 10: the referee's
findings), each number computed here: ``python -m pytest -q tests/test_paper_discrepancies.py``
reproduces them (``-s`` prints them)."""

import numpy as np
import pytest
import symengine as se

import hierlin as hl
from hierlin.engine.symbolic import is_structurally_zero, lie_derivative, lie_derivative_bar, signal
from hierlin.quadload.singularity import free_fall_period
from hierlin.studies.certify import certify
from tolerances import run_ode_bound

T_STAR = free_fall_period()  # 5.674 s


def _along(T, n=20001):
    """Margins along the saddle reference of period T (one period, n samples)."""
    return certify(hl.Saddle(T), search=False, n_samples=n)


def test_row14_pRe3_vanishes_with_a_tensioned_cable():
    """(p, R e3) = 0 on the reference for T* < T < 5.859 s although the tension stays >= 0.35 N."""
    inside = {T: _along(T) for T in (5.68, 5.7, 5.75, 5.8, 5.85, 5.859)}
    for T, c in inside.items():
        m = c.reference
        assert m["max_pRe3"] > 0 and m["min_tension"] > 0.34, (T, m["max_pRe3"], m["min_tension"])
        assert m["min_N1"] > 0  # not free fall: layer 1 is the one that fails
        assert c.first_failure[0] == "reference" and c.first_failure[2] == "pRe3", (T, c.first_failure)
    print({T: round(c.reference["max_pRe3"], 4) for T, c in inside.items()})
    assert inside[5.8].reference["max_pRe3"] == pytest.approx(0.2178, abs=1e-3)
    # the window's ends: free fall below T*, (p, R e3) < 0 from 5.8592 s on (R(3,3) fails there first)
    lo, hi = 5.85, 5.87
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _along(mid).reference["max_pRe3"] > 0 else (lo, mid)
    print("upper end", hi)
    assert hi == pytest.approx(5.859, abs=1e-3)
    assert T_STAR == pytest.approx(5.674, abs=1e-3) and _along(T_STAR - 1e-3).first_failure[2] == "N1"


def test_row15_hdd1_with_L_lacks_the_reference_term():
    """L-bar minus L on h1' = v_Lz - z_d' is exactly -z_d'': the display of h1'' with L drops it."""
    sys_ = hl.QuadLoad().symbolic()
    h1 = sys_.states[9] - signal("z_d")
    h1d = lie_derivative_bar(h1, sys_.drift, sys_)
    assert se.expand(h1d - (sys_.states[12] - signal("z_d", 1))) == 0
    diff = lie_derivative_bar(h1d, sys_.drift, sys_) - lie_derivative(h1d, sys_.drift, sys_)
    assert se.expand(diff + signal("z_d", 2)) == 0


def _decoupling_2222(sys_):
    q0, q1, q2, q3 = sys_.states[0:4]
    psi = se.atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 ** 2 + q3 ** 2))
    hs = [sys_.states[9], sys_.states[7], sys_.states[8], psi]  # z_L, x_L, y_L, psi
    for h in hs:  # relative degree >= 2 for every output: L_g h = 0 exactly
        assert all(is_structurally_zero(lie_derivative(h, g, sys_)) for g in sys_.fields)
    return [[lie_derivative(lie_derivative(h, sys_.drift, sys_), g, sys_) for g in sys_.fields] for h in hs]


def test_row16_static_2222_is_impossible_rank_2():
    sys_ = hl.QuadLoad().symbolic()
    A = _decoupling_2222(sys_)
    # the moments do not reach the load's acceleration: columns M1..M3 of the x_L rows are zero
    assert all(is_structurally_zero(A[i][j]) for i in range(3) for j in (1, 2, 3))
    rng = np.random.default_rng(16)
    ranks = []
    for _ in range(20):
        q = rng.normal(size=4)
        p = rng.normal(size=3)
        p /= np.linalg.norm(p)
        w = rng.normal(size=3)
        x = np.concatenate([q / np.linalg.norm(q), rng.normal(size=9), p, w - (w @ p) * p])
        sub = {s: float(v) for s, v in zip(sys_.states, x)}
        M = np.array([[float(se.sympify(a).subs(sub)) for a in row] for row in A])
        s = np.linalg.svd(M, compute_uv=False)
        ranks.append(int(np.sum(s > 1e-9 * s[0])))
    assert ranks == [2] * 20


def test_row17_drone_velocity_needs_eqs_1_and_3():
    """d/dt (x_L - l p) = v_L - l omega x p: the rows of x_L (eq. 1) and p (eq. 3), no input."""
    sys_ = hl.QuadLoad().symbolic()
    S, l = sys_.states, hl.QuadLoadParams().l
    x_B = [S[7 + i] - l * S[13 + i] for i in range(3)]
    v_L, p, w = S[10:13], S[13:16], S[16:19]
    wxp = [w[1] * p[2] - w[2] * p[1], w[2] * p[0] - w[0] * p[2], w[0] * p[1] - w[1] * p[0]]
    for i in range(3):
        assert se.expand(lie_derivative(x_B[i], sys_.drift, sys_) - (v_L[i] - l * wxp[i])) == 0
        assert all(is_structurally_zero(lie_derivative(x_B[i], g, sys_)) for g in sys_.fields)
    # the drift rows used are those of x_L and p only (eqs. 1 and 3)
    used = {j for i in range(3) for j, s in enumerate(S) if s in se.sympify(x_B[i]).free_symbols}
    assert used == {7, 8, 9, 13, 14, 15}


@pytest.fixture(scope="module")
def paper_run():
    m = hl.QuadLoad()
    return hl.simulate(m, hl.HierarchicalController(m, hl.Saddle(7.0)), hl.paper_initial_state(), 21.0)


def test_row18_omega_constraint_is_orthogonality_not_a_norm(paper_run):
    x = paper_run.x
    dots = np.abs(np.sum(x[:, 13:16] * x[:, 16:19], axis=1))
    norms = np.linalg.norm(x[:, 16:19], axis=1)
    print("max |(p, omega)|", dots.max(), "|omega| from", norms.min(), "to", norms.max())
    # (p, omega) = 0 exactly on the flow; the run's p and omega carry its integration error b (run_ode_bound,
    # per entry): |(p + dp, omega + domega)| <= |dp| |omega| + |domega| <= sqrt(3) b (max|omega| + 1)
    assert dots.max() < 2 * (1 + norms.max()) * run_ode_bound(paper_run)
    assert norms.min() == 0.0 and norms.max() == pytest.approx(0.742, abs=1e-3)


def test_row21_no_drone_under_the_load_for_T_between_Tstar_and_6():
    """p3 < 0 (load below the drone) on the whole reference for T* < T; p3 > 0 somewhere below T*."""
    assert _along(5.7).reference["max_p3"] == pytest.approx(-0.0245, abs=1e-3)
    for T in (5.68, 5.8, 5.9, 5.99):
        assert _along(T).reference["max_p3"] < 0, T
    assert _along(5.6).reference["max_p3"] > 0.05


def test_row22_xi0_depends_on_the_period():
    """xi(0) of eqs. 19-22 is that of T = 7 (with eq. 18): at T = 6 it differs."""
    xi = {}
    for T in (6.0, 7.0):
        ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(T))
        xi[T] = [np.round(a, 3) for a in ctrl.diagnostics(0.0, hl.paper_initial_state()).xi]
    np.testing.assert_allclose(xi[7.0][1], [-3, 0, 2.417, 0, -1.947, 0], atol=1e-3)
    np.testing.assert_allclose(xi[6.0][1], [-3, 0, 3.290, 0, -3.608, 0], atol=1e-3)
    np.testing.assert_allclose(xi[6.0][0], xi[7.0][0])  # xi1(0) = (-4, 0) for every T


def test_row20_table2_gains_are_1x6(paper_run):
    F = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0)).gains
    assert F[1].shape == (6,) and F[2].shape == (6,)
    np.testing.assert_allclose(F[1], [-1, -4.381, -9.098, -11.408, -9.098, -4.381], atol=1e-3)
