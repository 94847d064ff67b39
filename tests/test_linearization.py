"""The engine: relative degrees, structural zeros, errors, and a second system."""
import numpy as np
import pytest
import symengine as se

import hierlin as hl
from hierlin.control.hierarchical import quad_load_layers
from hierlin.quadload.model import model_constants
from hierlin.vehicles.quadrotor import Quadrotor, quadrotor_controller
from hierlin.engine.symbolic import lie_derivative, lie_derivative_bar


@pytest.fixture(scope="module")
def lin():
    system = hl.QuadLoad().symbolic()
    return hl.linearize(system, quad_load_layers(system.states))


def test_relative_degrees_and_dimension(lin):
    assert lin.relative_degrees == ((2,), (6, 6, 2))
    assert lin.dimension == 16


def test_lower_lie_derivatives_are_exactly_zero(lin):
    """Recompute every lower Lie derivative along every input field and check it is the exact
    symbolic zero (SymEngine equality after expansion, no floats)."""
    system = lin.system
    # layer 1 drift is f0; layer 2 drift is f1 = f0 + g01 u1 (eq. 11), rebuilt here from the
    # engine's beta1 and b1 with v1 a signal.
    l1, l2 = lin.layers
    u1 = (hl.signal("v1") - l1.b[0]) / l1.beta[0][0]
    f1 = [d + g * u1 for d, g in zip(system.drift, system.fields[0])]
    for layer, drift, inputs in ((l1, system.drift, range(4)), (l2, f1, range(1, 4))):
        for chain in layer.xi:
            for k, phi in enumerate(chain):
                if k + 1 < len(chain):  # below the relative degree
                    for i in inputs:
                        assert se.expand(lie_derivative(phi, system.fields[i], system)) == 0
                    # the chain is the sequence of L-bar derivatives along the layer's drift
                    assert se.expand(lie_derivative_bar(phi, drift, system) - chain[k + 1]) == 0
    assert l1.zero_checks == 7 and l2.zero_checks == 33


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
    assert np.all(res.max_deviation <= 1e-8), res.max_deviation
    assert np.abs(res.h[-1]).max() < 0.05  # converged to the saddle


def test_bare_quadrotor_compiled_equals_python():
    """The general engine's compiled kernel (Taylor-mode chains, constant drift terms such as
    gravity folded) for a second system: 1e-12 relative in u against the generated Python of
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
    assert np.max(np.linalg.norm(Uc - Up, axis=1) / scale) < 1e-12
    np.testing.assert_array_equal(c(t, X), Uc)
