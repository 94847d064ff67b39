import json
import re

import numpy as np
import pytest

import hierlin as hl
from tolerances import FEW_OPS, ode_bound, roundoff, run_ode_bound


def _eig_tol(M) -> float:
    """The error of exp(M t) xi0 by the eigendecomposition M = V diag(w) V^-1, relative to
    |xi0|: the computed decomposition is exact for M + E with |E| <= roundoff(r^3) |M| (the QR
    algorithm is backward stable, r^3 operations), and exp((M + E) t) - exp(M t) is at most
    cond(V) |E| t e^(-a t) <= cond(V) |E| / (e a), a = min |Re w| (the product's own rounding,
    cond(V) roundoff(r^2), is smaller). For lqr_gain(6): cond(V) = 319, |M| = 18.3, a = 0.43: 1.6e-10."""
    w, V = np.linalg.eig(M)
    a = float(np.min(np.abs(w.real)))
    return roundoff(M.shape[0] ** 3, condition=np.linalg.cond(V) * np.linalg.norm(M, 2) / (np.e * a))


def test_paper_run_is_exactly_linear(paper_run):
    """Fig. 7: over three periods at T = 7 from eq. (18), h_i - L_i stays at integrator level."""
    assert paper_run.status is hl.Status.COMPLETED
    assert paper_run.t[-1] == pytest.approx(21.0)
    # h - L is the integration's error (the exact closed loop has h = L): its error control's bound
    assert np.all(paper_run.max_deviation <= run_ode_bound(paper_run)), paper_run.max_deviation
    # the outputs themselves are O(1): the deviation is not small because h is
    assert np.abs(paper_run.h).max() > 2.9


def test_paper_run_norms_and_monitors(paper_run):
    """Fig. 6: the constraints hold; Fig. 3: beta1 and det beta2 stay positive."""
    x = paper_run.x
    # DOP853 keeps no invariant: the constraints drift by the integration's error, each entry's
    # within run_ode_bound; a norm of 3 or 4 of them by at most 2 of that, (p, omega) by
    # |delta p| |omega| + |delta omega| (<= 2 (1 + max|omega|) of it); the norm's own rounding FEW_OPS
    entry = run_ode_bound(paper_run)
    assert np.abs(np.linalg.norm(x[:, 0:4], axis=1) - 1).max() <= 2 * entry + FEW_OPS
    assert np.abs(np.linalg.norm(x[:, 13:16], axis=1) - 1).max() <= 2 * entry + FEW_OPS
    omega = np.abs(x[:, 16:19]).max()
    assert np.abs(np.sum(x[:, 13:16] * x[:, 16:19], axis=1)).max() <= 2 * (1 + omega) * entry + FEW_OPS
    assert paper_run.beta1.min() > 0 and paper_run.det_beta2.min() > 0
    assert paper_run.tension.min() > 0


def test_paper_run_converges_to_reference(paper_run):
    assert np.abs(paper_run.h[-1]).max() < 1e-3


def test_result_remembers_how_it_was_made(paper_run):
    s = paper_run.settings
    # tol: not a bound: simulate's default solver settings, recorded and compared for equality
    assert (s["method"], s["rtol"], s["atol"]) == ("DOP853", 1e-10, 1e-12)
    assert s["params"]["m_B"] == 0.2 and len(s["gains"]) == 4
    assert "Saddle" in s["reference"] and s["hierlin_version"] == hl.__version__
    json.dumps(s)  # serializable


def test_linear_response_is_the_matrix_exponential(paper_run, ctrl7):
    # the stored L_i are exp((A+BF) t) xi(0): check against an independent integration of the
    # linear ODE with a tight RK45
    import scipy.integrate

    M = ctrl7.closed_loop[1]
    xi0 = paper_run.xi[1][0]
    sol = scipy.integrate.solve_ivp(lambda t, z: M @ z, (0, 21), xi0,
                                    t_eval=paper_run.t, rtol=1e-12, atol=1e-14)
    # tol: RK45's error control at its rtol 1e-12, atol 1e-14 over at most nfev / 6 steps (6 evaluations
    # each): 4.9e-9 here; and the eigendecomposition's rounding (_eig_tol, relative to |xi(0)|)
    tol = ode_bound(1e-12, 1e-14, sol.nfev // 6, np.abs(sol.y).max()) + _eig_tol(M) * np.linalg.norm(xi0)
    np.testing.assert_allclose(paper_run.linear[1], sol.y.T, atol=tol)


def test_transient_from_eq18_at_T6_meets_R33(model):
    """From eq. (18) the T = 6 transient tilts the drone to R(3,3) = 0 (thrust horizontal): the
    run must stop there and say so, not return NaN."""
    ctrl = hl.HierarchicalController(model, hl.Saddle(6.0))
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=18.0)
    assert res.status is hl.Status.SINGULAR_DECOUPLING
    assert "R(3,3)" in res.message
    assert 2.0 < res.t_final < 3.0
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u))
    with pytest.raises(hl.SimulationError) as err:
        hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=18.0, throw=True)
    assert err.value.result.status is hl.Status.SINGULAR_DECOUPLING


def test_free_fall_reference_stops_at_N1(model):
    """A hover reference far below the load: v1 = -h1 - ... asks for more downward acceleration
    than gravity, N1 = v1 + g + z_d'' < 0 at once: the cable cannot stay taut. The run starts on
    the singular side of N1, a condition of the decoupling matrix (det beta2 has N1 as a factor),
    so it ends at t = 0 with SINGULAR_DECOUPLING, naming N1 first among the violated conditions
    (zero thrust and the tension follow from it)."""
    ctrl = hl.HierarchicalController(model, hl.Hover(position=(0, 0, -20.0)))
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=5.0)
    assert res.status is hl.Status.SINGULAR_DECOUPLING
    assert res.t_final == 0.0
    assert re.search(r"the initial state is singular: N1 \(", res.message), res.message  # N1 listed first


def test_bad_simulation_arguments(model, ctrl7):
    x0 = hl.paper_initial_state()
    with pytest.raises(hl.InvalidInputError, match="t_end"):
        hl.simulate(model, ctrl7, x0, t_end=-1.0)
    with pytest.raises(hl.InvalidInputError, match="method"):
        hl.fly(model, ctrl7, x0, t_end=1.0, method="Euler")
    with pytest.raises(hl.InvalidInputError, match="x0"):
        hl.simulate(model, ctrl7, np.tile(x0, (2, 1)), t_end=1.0)
    with pytest.raises(hl.InvalidInputError, match="t_eval"):
        hl.simulate(model, ctrl7, x0, t_end=1.0, t_eval=[0.5, 0.2])


@pytest.mark.parametrize("poles", [None, [-1.0, -1.0], [-0.5, -0.5, -2.0, -2.0, -3.0, -3.0],
                                   [-0.3, -0.9, -1.2, -2.0, -2.5, -4.0]])
def test_linear_response_equals_expm(poles):
    """L_i(t) = exp(M t) xi0 by the eigendecomposition (well-conditioned V) or expm (repeated
    poles): equal to scipy.linalg.expm at every time, to the eigendecomposition's rounding
    (_eig_tol, 1.6e-10 relative for lqr_gain(6); measured 1.4e-14); where cond(V) > 1e3 the
    code takes scipy.linalg.expm at every time itself (200 distinct spacings, more than its 64),
    the same call on the same arrays as the reference: equal bits."""
    import scipy.linalg

    from hierlin.engine.gains import closed_loop_matrix, lqr_gain, pole_gain
    from hierlin.sim.api import linear_response

    F = lqr_gain(6) if poles is None else pole_gain(poles)
    M = closed_loop_matrix(F)
    rng = np.random.default_rng(len(poles or []))
    xi0 = rng.normal(size=M.shape[0]) * 3
    t = np.sort(rng.uniform(0, 30, 200))
    expect = scipy.linalg.expm(t[:, None, None] * M[None]) @ xi0
    got = linear_response(M, xi0, t)
    if np.linalg.cond(np.linalg.eig(M)[1]) > 1e3:
        np.testing.assert_array_equal(got, expect)
    else:
        assert np.max(np.abs(got - expect)) <= _eig_tol(M) * np.linalg.norm(xi0)
