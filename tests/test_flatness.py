import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import Jet, flat_to_state
from tolerances import FEW_OPS, LAW_CONDITION, law_roundoff, run_ode_bound


def test_jet_arithmetic_against_closed_forms():
    # f(t) = e^t sin t around t0 = 0.3: products, quotients, sqrt against sympy-free closed forms
    t0 = 0.3
    K = 6
    ex = Jet.from_derivatives(np.full(K + 1, np.exp(t0)))                  # e^t
    sin = Jet.from_derivatives([np.sin(t0 + k * np.pi / 2) for k in range(K + 1)])
    cos = Jet.from_derivatives([np.cos(t0 + k * np.pi / 2) for k in range(K + 1)])
    prod = (ex * sin).derivatives()
    # d^k (e^t sin t) = 2^(k/2) e^t sin(t + k pi/4)
    ref = [2 ** (k / 2) * np.exp(t0) * np.sin(t0 + k * np.pi / 4) for k in range(K + 1)]
    # tol: the Cauchy product's (K+1)^2 = 49 operations at condition sum|terms| / |sum| <= 8.5 (k = 4), and libm's
    # few ulp in exp, sin: roundoff(49, condition=8.5) = 1.3e-13; 1e-12 kept
    np.testing.assert_allclose(prod, ref, rtol=1e-12)
    # (sin / cos) = tan; tan' = 1 + tan^2
    tan = sin / cos
    # tol: two series recursions of K^2 = 36 operations each (the quotient's: condition <= 1.9 a step, over 6
    # steps; tan^2's: positive terms), condition 10: roundoff(72, condition=10) = 1.9e-13; 1e-12 kept
    np.testing.assert_allclose(tan.derivative().c[..., :K], (1 + tan * tan).c[..., :K], rtol=1e-12)
    # sqrt(e^t) = e^(t/2): derivatives e^(t0/2) / 2^k
    # tol: the square root's recursion, K^2 = 36 operations on positive terms of the result's size, and
    # libm's exp: roundoff(36, condition=10) = 1.3e-13; 1e-12 kept
    np.testing.assert_allclose(ex.sqrt().derivatives(), [np.exp(t0 / 2) / 2**k for k in range(K + 1)], rtol=1e-12)
    # cos_sin of a jet psi(t) = t^2 at t0: compare with sin(t^2) derivatives by finite differences
    psi = Jet.from_derivatives([t0**2, 2 * t0, 2.0])
    c, s = psi.cos_sin()
    h = 1e-4
    d2 = (np.sin((t0 + h) ** 2) - 2 * np.sin(t0**2) + np.sin((t0 - h) ** 2)) / h**2
    assert s.derivatives()[2] == pytest.approx(d2, rel=1e-6)
    assert c.value() == pytest.approx(np.cos(t0**2))


def test_hover_flat_outputs_give_hover(model):
    D = np.zeros((7, 3))
    D[0] = [1.0, 2.0, 3.0]
    fs = flat_to_state(D, np.array([0.4, 0, 0]), model.params)
    # the quaternion one formula two ways (from R's cos, sin of the yaw, and from the half angle), the
    # rest copied or exact zeros: FEW_OPS; the thrust's few operations, of size m g: FEW_OPS relative
    np.testing.assert_allclose(fs.x, hl.hover_state([1.0, 2.0, 3.0], yaw=0.4), atol=FEW_OPS)
    mg = model.params.m_total * model.params.g
    np.testing.assert_allclose(fs.u, [mg, 0, 0, 0], atol=FEW_OPS * mg)
    assert fs.tension == pytest.approx(model.params.m_L * model.params.g)


@pytest.fixture(scope="module")
def analytic7(ctrl7, paper_run):
    return analytic_solution(ctrl7, hl.paper_initial_state(), paper_run.t)


def _align(x):
    x = np.array(x)
    x[:, 0:4] *= np.where(x[:, 0] < 0, -1.0, 1.0)[:, None]
    return x


def test_analytic_solution_equals_simulation(analytic7, paper_run):
    """§4: the nonlinear closed loop's trajectory without integrating it; the difference is the
    integrator's error: its error control's bound run_ode_bound (rtol 1e-10, atol 1e-12, 456
    steps, max|x| 4.4: 2e-7; measured 2.8e-10), plus the flatness map's own rounding (the law's
    arithmetic, law_roundoff); the inputs k(x) carry the states' error amplified by the law
    (LAW_CONDITION); h = x_L - x_d, state entries."""
    ode = run_ode_bound(paper_run)
    assert np.abs(_align(paper_run.x) - _align(analytic7.x)).max() <= ode + law_roundoff(analytic7.x)
    assert np.abs(paper_run.u - analytic7.u).max() <= LAW_CONDITION * ode + law_roundoff(analytic7.u)
    assert np.abs(paper_run.h - analytic7.h).max() <= ode + law_roundoff(analytic7.h)


def test_analytic_solution_is_a_solution(model, ctrl7):
    """Independent of the simulation: the analytic state satisfies the model's ODE, x' = f(x, u),
    with x' from a 4th-order central difference of the analytic states (dt = 2e-3, truncation
    ~ dt^4 |x^(5)| / 30 and rounding ~ 1e-16 |x| / dt, both below 1e-7 here) and u the
    controller's input at the analytic state."""
    t = np.arange(0.0, 7.0, 2e-3)
    a = analytic_solution(ctrl7, hl.paper_initial_state(), t)
    x, dt = a.x, t[1] - t[0]
    fd = (-x[4:] + 8 * x[3:-1] - 8 * x[1:-3] + x[:-4]) / (12 * dt)
    xdot = model.dynamics(x[2:-2], ctrl7(t[2:-2], x[2:-2]))
    assert np.abs(fd - xdot).max() < 1e-6
    # the law at the analytic state and the flatness map's input: the same input by two formulas of the
    # law's size (LAW_OPERATIONS each): roundoff(8000, condition=LAW_CONDITION) = 2e-11, within law_roundoff
    np.testing.assert_allclose(ctrl7(t, x), a.u, atol=law_roundoff(a.u))


def test_flatness_map_is_singular_in_free_fall(model):
    D = np.zeros((7, 3))
    D[2] = [0, 0, -model.params.g]  # a_L = -g e3
    with pytest.raises(hl.SingularStateError, match="free fall"):
        flat_to_state(D, np.zeros(3), model.params)


def test_flatness_map_bad_shapes(model):
    with pytest.raises(hl.InvalidInputError, match=r"\(\.\.\., 7, 3\)"):
        flat_to_state(np.zeros((6, 3)), np.zeros(3))
    with pytest.raises(hl.InvalidInputError, match="NaN"):
        flat_to_state(np.full((7, 3), np.nan), np.zeros(3))
