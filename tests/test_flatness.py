import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import Jet, flat_to_state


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
    np.testing.assert_allclose(prod, ref, rtol=1e-12)
    # (sin / cos) = tan; tan' = 1 + tan^2
    tan = sin / cos
    np.testing.assert_allclose(tan.derivative().c[..., :K], (1 + tan * tan).c[..., :K], rtol=1e-12)
    # sqrt(e^t) = e^(t/2): derivatives e^(t0/2) / 2^k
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
    np.testing.assert_allclose(fs.x, hl.hover_state([1.0, 2.0, 3.0], yaw=0.4), atol=1e-14)
    np.testing.assert_allclose(fs.u, [model.params.m_total * model.params.g, 0, 0, 0], atol=1e-13)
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
    integrator's error (rtol 1e-10), bound 1e-7 over t in [0, 21] and all 19 components."""
    assert np.abs(_align(paper_run.x) - _align(analytic7.x)).max() <= 1e-7
    assert np.abs(paper_run.u - analytic7.u).max() <= 1e-7
    assert np.abs(paper_run.h - analytic7.h).max() <= 1e-8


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
    np.testing.assert_allclose(ctrl7(t, x), a.u, atol=1e-9)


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
