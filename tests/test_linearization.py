"""The engine: relative degrees, structural zeros, errors, and a second system."""
import numpy as np
import pytest
import symengine as se
import sympy as sp
from fractions import Fraction

import hierlin as hl
from hierlin.control.hierarchical import quad_load_layers
from hierlin.quadload.model import model_constants
from hierlin.vehicles.quadrotor import Quadrotor, quadrotor_controller
from hierlin.engine.symbolic import lie_derivative, lie_derivative_bar
from tolerances import LAW_ROUNDOFF, run_ode_bound


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_linearization")


@pytest.fixture(scope="module")
def lin():
    system = hl.QuadLoad().symbolic()
    return hl.linearize(system, quad_load_layers(system.states))


def test_relative_degrees_and_dimension(lin):
    assert lin.relative_degrees == ((2,), (6, 6, 2))
    assert lin.dimension == 16


_PARAMS = sp.symbols("m_B m_L l g J_1 J_2 J_3", positive=True)


def _sympy_model(monkeypatch):
    """The model's fields (hierlin.quadload.model.control_affine_fields, the code the plant
    runs) evaluated on plain SymPy symbols, the parameters symbols too (m_B, m_L, l, g and a
    diagonal J_B): no SymEngine, no engine code."""
    import hierlin.quadload.model as model_module

    m_B, m_L, l, g, J1, J2, J3 = _PARAMS

    def sympy_constants(params, exact=False):
        J = sp.diag(J1, J2, J3)
        return m_B, m_L, l, g, J, J.inv()

    monkeypatch.setattr(model_module, "model_constants", sympy_constants)
    x = sp.symbols(model_module.STATE_NAMES)
    f0, g_fields = model_module.control_affine_fields(list(x), hl.QuadLoadParams())
    return x, [sp.sympify(c) for c in f0], [[sp.sympify(c) for c in gi] for gi in g_fields]


def test_lower_lie_derivatives_are_exactly_zero(lin, monkeypatch):
    """Recompute the chains with plain ``sympy.diff`` from the model's fields, independently of
    the engine's differentiator, for symbolic parameters: every Lie derivative along an input
    field below the relative degree is the exact zero (as built, or after ``sympy.cancel``,
    never by a float test); at the relative degree an input enters (nonzero, exactly, at a
    rational point); and the engine's chains (Table 2 parameters) equal these, exactly, at
    random rational states."""
    x, f0, (g_f, *g_M) = _sympy_model(monkeypatch)
    signals = {name: sp.symbols(f"{name}__d0:10") for name in ("x_d", "y_d", "z_d", "psi_d", "v1")}
    rng = np.random.default_rng(7)
    point = {v: sp.Rational(int(rng.integers(-9, 10)) or 1, int(rng.integers(1, 7)))
             for v in (*x, *_PARAMS, *(s for jet in signals.values() for s in jet))}

    def lie(phi, field):
        return sp.Add(*[sp.diff(phi, xi) * fi for xi, fi in zip(x, field) if fi != 0])

    def d_dt(phi, drift):   # along the drift, the signals as functions of time
        out = lie(phi, drift)
        for jet in signals.values():
            out += sum(sp.diff(phi, jet[k]) * jet[k + 1] for k in range(9))
        return out

    def chain(h, drift, inputs, max_degree=8):
        """(phi_0, ..., phi_{r-1}), r and the number of exact zeros shown."""
        phis, zeros = [h], 0
        for k in range(max_degree):
            phi = phis[-1]
            L = [lie(phi, gi) for gi in inputs]
            if any(Li != 0 for Li in L) and all(Li.xreplace(point) == 0 for Li in L):
                phi = phis[-1] = sp.cancel(phi)          # spurious terms: normalize, exactly
                L = [sp.cancel(lie(phi, gi)) for gi in inputs]
            if any(Li != 0 for Li in L):
                assert any(Li.xreplace(point) != 0 for Li in L)   # an input enters: r = k + 1
                return phis, k + 1, zeros
            zeros += len(inputs)
            phis.append(d_dt(phi, drift))
        raise AssertionError("no relative degree")

    zd, xd, yd, psid, v1 = (signals[n] for n in ("z_d", "x_d", "y_d", "psi_d", "v1"))
    m_B, m_L = _PARAMS[:2]
    q0, q1, q2, q3 = x[0:4]
    p1, p2, p3 = x[13:16]
    # layer 1: h1 = x_L3 - z_d along f0, inputs f, M1..M3
    chain1, r1, zeros1 = chain(x[9] - zd[0], f0, [g_f, *g_M])
    assert r1 == 2 and zeros1 == 4
    # at the relative degree only the thrust enters: the moments' fields give exact zeros (the
    # engine's 7 checks of layer 1: 4 below the degree, 3 for the later layer's inputs)
    assert all(lie(chain1[1], gi) == 0 for gi in g_M) and lin.layers[0].zero_checks == 7
    beta1 = sp.cancel(lie(chain1[1], g_f))
    pRe3 = p1 * 2 * (q1 * q3 + q0 * q2) + p2 * 2 * (q2 * q3 - q0 * q1) + p3 * (1 - 2 * (q1**2 + q2**2))
    assert sp.cancel(beta1 - p3 * pRe3 / (m_B + m_L)) == 0       # p3 (p, R e3) / (m_B + m_L)
    b1 = sp.cancel(d_dt(chain1[1], f0))                           # includes -z_d''
    # layer 2: f1 = f0 + g01 u1 with u1 = (v1 - b1) / beta1 (eq. 11), inputs M1..M3
    u1 = (v1[0] - b1) / beta1
    f1 = [sp.cancel(a + b * u1) if b != 0 else a for a, b in zip(f0, g_f)]
    psi = sp.atan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2**2 + q3**2))
    chains2 = [chain(h, f1, g_M) for h in (x[7] - xd[0], x[8] - yd[0], psi - psid[0])]
    assert [r for _, r, _ in chains2] == [6, 6, 2]
    assert sum(z for _, _, z in chains2) == 33 == lin.layers[1].zero_checks
    # the engine's chains (Table 2 parameters, SymEngine) equal these at rational points
    P = hl.QuadLoadParams()
    table2 = {m_B: Fraction(P.m_B), m_L: Fraction(P.m_L), _PARAMS[2]: Fraction(P.l),
              _PARAMS[3]: Fraction(P.g), _PARAMS[4]: Fraction(P.J_B[0][0]),
              _PARAMS[5]: Fraction(P.J_B[1][1]), _PARAMS[6]: Fraction(P.J_B[2][2])}
    l1, l2 = lin.layers
    for trial in range(2):
        pt = {v: sp.Rational(int(rng.integers(-9, 10)) or 1, int(rng.integers(1, 7))) for v in point}
        pt.update({k: sp.Rational(v) for k, v in table2.items()})
        pt_se = {se.Symbol(str(k)): se.Rational(int(v.p), int(v.q)) for k, v in pt.items()}
        for ours, theirs in ((chain1, l1.xi[0]), *((c, t) for (c, _, _), t in zip(chains2, l2.xi))):
            assert len(ours) == len(theirs)
            for a, b in zip(ours, theirs):
                theirs_at = se.sympify(b).xreplace(pt_se)
                if a.has(sp.atan2):                       # psi itself: not rational, compare floats
                    # tol: SymEngine's double atan2 of the two rationals, each rounded once (eps / 2, at most eps / 2 in
                    # psi by atan2's condition |x dy - y dx| / (x^2 + y^2)) and libm's 1 ulp, against SymPy's correctly
                    # rounded value: under 2 ulp of max(1, |psi|) = 4.4e-16 relative, 4.5 eps below 1e-15
                    assert float(theirs_at) == pytest.approx(float(a.xreplace(pt)), rel=1e-15, abs=1e-15)
                else:
                    assert sp.Rational(str(theirs_at)) == a.xreplace(pt)


def test_engine_reports_reference_orders(lin):
    # x, y chains need 6 derivatives of x_d, y_d; z_d enters u1 with its second derivative and
    # is differentiated four more times in layer 2; v1 up to order 4 comes from eq. (13).
    assert lin.signal_orders == {"x_d": 6, "y_d": 6, "z_d": 6, "psi_d": 2, "v1": 4}


def test_beta1_closed_form(lin):
    """beta1 = p3 (p, R e3) / (m_B + m_L) (§3.3), symbolically."""
    s = dict(zip([str(v) for v in lin.system.states], lin.system.states))
    R = hl.quat_to_rot(s["q0"], s["q1"], s["q2"], s["q3"])
    pRe3 = s["p1"] * R[0][2] + s["p2"] * R[1][2] + s["p3"] * R[2][2]
    m_B, m_L, *_ = model_constants(hl.QuadLoadParams(), exact=True)
    assert se.expand(lin.layers[0].beta[0][0] - s["p3"] * pRe3 / (m_B + m_L)) == 0


def test_non_decoupled_layers_are_refused():
    system = hl.QuadLoad().symbolic()
    q = system.states[0:4]
    psi = hl.yaw_of_quat(q, atan2=se.atan2)
    # yaw with M3 alone first: M1, M2 (a later layer) enter psi'' as well
    layers = [hl.Layer((psi,), ("M3",)), hl.Layer((system.states[7], system.states[8]), ("M1", "M2"))]
    with pytest.raises(hl.LinearizationError, match="not directionally decoupled"):
        hl.linearize(system, layers)


def test_no_relative_degree_is_refused():
    system = hl.QuadLoad().symbolic()
    q = system.states[0:4]
    norm2 = sum(c * c for c in q)  # ‖q‖² is invariant: all its derivatives vanish identically
    with pytest.raises(hl.LinearizationError, match="relative degree"):
        hl.linearize(system, [hl.Layer((norm2,), ("f",))], max_relative_degree=4)


def test_layer_errors():
    system = hl.QuadLoad().symbolic()
    with pytest.raises(hl.LinearizationError, match="square"):
        hl.Layer((system.states[9],), ("f", "M1"))
    with pytest.raises(hl.LinearizationError, match="not one of"):
        hl.linearize(system, [hl.Layer((system.states[9],), ("thrust",))])
    with pytest.raises(hl.LinearizationError, match="more than one layer"):
        hl.linearize(system, [hl.Layer((system.states[9],), ("f",)), hl.Layer((system.states[8],), ("f",))])


def test_bare_quadrotor_by_the_same_engine():
    model = Quadrotor()
    ctrl = quadrotor_controller(model, hl.Saddle(7.0))
    assert ctrl.relative_degrees == ((2,), (4, 4, 2)) and ctrl.dimension == 12
    x0 = np.zeros(13)
    x0[0] = 1.0
    res = hl.simulate(model, ctrl, x0, t_end=14.0)
    assert res.status is hl.Status.COMPLETED
    # the linear response is exact, so h - L is the integration's error: the run's own bound (8e-8: 182 steps)
    assert np.all(res.max_deviation <= run_ode_bound(res)), res.max_deviation
    assert np.abs(res.h[-1]).max() < 0.05  # converged to the saddle


def test_bare_quadrotor_compiled_equals_python():
    """The general engine's compiled kernel (Taylor-mode chains, constant drift terms such as
    gravity folded) for a second system: LAW_ROUNDOFF of max(1, |u|) against the generated Python of
    the symbolic chains, one state and batched."""
    model = Quadrotor()
    c = quadrotor_controller(model, hl.Saddle(7.0), backend="compiled")
    p = quadrotor_controller(model, hl.Saddle(7.0), backend="python")
    assert c.backend == "compiled" and c.kernel_operations < p.n_operations
    rng = np.random.default_rng(3)
    X = np.zeros((50, 13))
    X[:, 0:4] = rng.normal(size=(50, 4)) * [3, 1, 1, 1]
    X[:, 0:4] /= np.linalg.norm(X[:, 0:4], axis=1, keepdims=True)
    X[:, 4:] = rng.normal(size=(50, 9))
    t = rng.uniform(0, 7, 50)
    Up = np.array([p(ti, xi) for ti, xi in zip(t, X)])
    Uc = np.array([c(ti, xi) for ti, xi in zip(t, X)])
    scale = np.linalg.norm(Up, axis=1)
    # the law's two evaluations: LAW_ROUNDOFF of max(1, |u|) (measured 5e-15 relative)
    assert np.max(np.linalg.norm(Uc - Up, axis=1) / np.maximum(1.0, scale)) < LAW_ROUNDOFF
    np.testing.assert_array_equal(c(t, X), Uc)
