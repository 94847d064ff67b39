"""Taylor-mode chains (hierlin.codegen.taylor) against closed forms and against the engine's nested Lie
derivatives, which are an independent derivation of the same numbers."""
import math

import numpy as np
import pytest
import symengine as se
from hypothesis import given, settings, strategies as st
from fuzzing import examples

import hierlin as hl
from hierlin.control.hierarchical import _quad_load_linearization
from hierlin.codegen.python import generate_python
from hierlin.engine.symbolic import ControlAffineSystem, lie_derivative_bar, signal
from hierlin.codegen.taylor import TaylorUnsupported, taylor_program
from conftest import random_states
from tolerances import LAW_CONDITION, roundoff

x, y = se.symbols("x y")


def run(prog, **vals):
    return np.array(prog.python_function()(*[vals[a] for a in prog.arg_names]))


def closed_form_tol(prog, condition=1.0):
    """The rounding of a Taylor program against a closed form: the program's operations plus ~10
    of the closed form (k!, a power), :func:`tolerances.roundoff`; condition 1 where each
    coefficient's recurrence has a single term (x' = 1) or terms of one sign (x' = x^2)."""
    return roundoff(prog.n_operations + 10, condition=condition)


@pytest.mark.parametrize("x0", [0.3, -1.7, 2.5])
def test_riccati_closed_form(x0):
    """x' = x^2: x(t) = x0 / (1 - x0 t), so x^(k)(0) = k! x0^(k+1)."""
    prog = taylor_program([x**2], [x], [x], [8])
    expect = [math.factorial(k) * x0 ** (k + 1) for k in range(9)]
    np.testing.assert_allclose(run(prog, x=x0), expect, rtol=closed_form_tol(prog))  # tol: 53 ops, 1.7e-14


@pytest.mark.parametrize("alpha", [-1, -2, 0.5, -0.5, 1.5, 3])
def test_powers_and_quotients_closed_form(alpha):
    """h = x^alpha (and 1/(1+x) as a quotient) along x' = 1: falling factorials."""
    x0 = 1.7
    prog = taylor_program([se.Integer(1)], [x], [x ** se.sympify(alpha) if alpha != 0.5 else se.sqrt(x),
                                                 se.Integer(2) / (1 + x)], [6, 6])
    out = run(prog, x=x0).reshape(2, 7)
    fall = [math.prod(alpha - j for j in range(k)) * x0 ** (alpha - k) for k in range(7)]
    quot = [2.0 * (-1) ** k * math.factorial(k) / (1 + x0) ** (k + 1) for k in range(7)]
    np.testing.assert_allclose(out[0], fall, rtol=closed_form_tol(prog))  # tol: <= 65 ops, 1.9e-14
    np.testing.assert_allclose(out[1], quot, rtol=closed_form_tol(prog))


@pytest.mark.parametrize("x0", [0.0, 0.7, -2.1])
def test_sin_cos_exp_closed_form(x0):
    """Along x' = 1: sin(x)^(k) = sin(x + k pi/2), cos likewise, exp(2x)^(k) = 2^k exp(2x)."""
    prog = taylor_program([se.Integer(1)], [x], [se.sin(x), se.cos(x), se.exp(2 * x)], [7, 7, 7])
    out = run(prog, x=x0).reshape(3, 8)
    k = np.arange(8)
    # tol: 64 ops, values <= 1 so the zeros of sin and cos take the same bound absolute: 1.9e-14 each
    tol = closed_form_tol(prog)
    np.testing.assert_allclose(out[0], np.sin(x0 + k * np.pi / 2), rtol=tol, atol=tol)
    np.testing.assert_allclose(out[1], np.cos(x0 + k * np.pi / 2), rtol=tol, atol=tol)
    np.testing.assert_allclose(out[2], 2.0 ** k * np.exp(2 * x0), rtol=tol)


def test_pendulum_with_a_trigonometric_drift():
    """theta'' = -sin(theta): the Taylor derivatives of theta match nested Lie derivatives."""
    th, om = se.symbols("th om")
    system = ControlAffineSystem.from_fields("p", ["th", "om"], [], lambda xs: ([xs[1], -se.sin(xs[0])], []))
    chain = [th]
    for _ in range(6):
        chain.append(lie_derivative_bar(chain[-1], system.drift, system))
    prog = taylor_program(system.drift, system.states, [th], [6])
    vals = {"th": 0.9, "om": -0.4}
    expect = [float(e.subs({th: 0.9, om: -0.4})) for e in chain]
    # tol: 62 ops + the chain's 32; theta^(6) = 0.26 from terms summing to 2.5: roundoff(100, condition=10)
    np.testing.assert_allclose(run(prog, **vals), expect, rtol=roundoff(100, condition=10))


def test_signals_are_their_jets():
    """h = s * x along x' = 0: h^(k) = s^(k) x; a signal symbol s__d2 starts at s''."""
    s0, s2 = signal("s", 0), signal("s", 2)
    prog = taylor_program([se.Integer(0)], [x], [s0 * x, s2 + x], [4, 3])
    jet = {f"s__d{k}": float(k + 1) ** 2 for k in range(6)}
    out = run(prog, x=0.5, **jet)
    # tol: exact in binary (small integers times 0.5, sums with zeros): 1e-15 allows a few ulp, no rounding is due
    np.testing.assert_allclose(out[:5], [0.5 * jet[f"s__d{k}"] for k in range(5)], rtol=1e-15)
    np.testing.assert_allclose(out[5:], [jet["s__d2"] + 0.5] + [jet[f"s__d{k}"] for k in (3, 4, 5)],
                               rtol=1e-15)  # tol: exact, as above


def test_only_needed_jets_are_arguments():
    """x' = s: x(3) = s'', so the third derivative needs the jet up to s'' and no further."""
    prog = taylor_program([signal("s", 0)], [x], [x], [3], available={"s": 2})
    assert set(prog.arg_names) == {"x", "s__d0", "s__d1", "s__d2"}
    np.testing.assert_allclose(run(prog, x=1.0, s__d0=2.0, s__d1=3.0, s__d2=5.0), [1, 2, 3, 5])
    with pytest.raises(TaylorUnsupported, match="order 3"):
        taylor_program([signal("s", 0)], [x], [x], [4], available={"s": 2})


def test_unsupported_functions_are_refused():
    with pytest.raises(TaylorUnsupported, match="atan2"):
        taylor_program([se.Integer(1)], [x], [se.atan2(x, 1 + x)], [2])
    with pytest.raises(TaylorUnsupported, match="tan"):
        taylor_program([se.tan(x)], [x], [x], [2])


# random rational expressions in x, y and a signal, drift random too; compared with lie_derivative_bar
_leaf = st.sampled_from([x, y, signal("s", 0), se.Integer(2), se.Rational(-3, 7)])


def _combine(children):
    return st.one_of(
        st.tuples(children, children).map(lambda ab: ab[0] + ab[1]),
        st.tuples(children, children).map(lambda ab: ab[0] * ab[1]),
        st.tuples(children, children).map(lambda ab: ab[0] / (se.Integer(3) + ab[1] ** 2)),
        children.map(lambda a: se.sqrt(se.Integer(2) + a ** 2)),
        children.map(lambda a: a ** 3),
        children.map(lambda a: se.sin(a) + se.cos(2 * a)),
    )


_expr = st.recursive(_leaf, _combine, max_leaves=6)


def _depends_on_the_state(e) -> bool:
    return any(se.diff(e, v) != 0 for v in (x, y))


#: outputs that depend on the state: a random expression times a state variable plus another,
#: kept only if its derivative in x or y is not zero (drawn from _expr alone, 56 of 150 outputs
#: did not depend on the state and 31 were constants, whose chains are trivially zero; now 0)
_output = st.tuples(_expr, st.sampled_from([x, y]), _expr).map(lambda t: t[0] * t[1] + t[2]).filter(
    _depends_on_the_state)


@settings(max_examples=examples(150), deadline=None, derandomize=True, database=None)
@given(h=_output, fx=_expr, fy=_expr, order=st.integers(1, 4),
       point=st.tuples(*[st.floats(-1.5, 1.5) for _ in range(2 + 6)]))
def test_matches_nested_lie_derivatives(h, fx, fy, order, point):
    """Taylor mode equals nested Lie derivatives (the engine's lie_derivative_bar) for random
    outputs h(x, y, s) that depend on the state, along random drifts, orders 1 to 4."""
    assert _depends_on_the_state(h)
    system = ControlAffineSystem.from_fields("t", ["x", "y"], [], lambda xs: ([fx, fy], []))
    chain = [se.sympify(h)]
    for _ in range(order):
        chain.append(lie_derivative_bar(chain[-1], [fx, fy], system))
    prog = taylor_program([fx, fy], [x, y], [h], [order])
    vals = {"x": point[0], "y": point[1]}
    vals.update({f"s__d{k}": point[2 + k] for k in range(6)})
    sub = {se.Symbol(k): v for k, v in vals.items()}
    expect = np.array([float(se.sympify(e).subs(sub)) for e in chain])
    got = run(prog, **vals)
    # tol: random expressions, no a-priori condition: loose, roundoff(1e4, condition=4e3); Taylor side <= 423 ops
    np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-9 * (1 + np.abs(expect).max()))


@pytest.fixture(scope="module")
def lin():
    return _quad_load_linearization(hl.QuadLoad().params)


@pytest.mark.parametrize("layer_index", [0, 1])
def test_quad_load_chains_match_the_engine(lin, layer_index):
    """Every Taylor-supported output of both layers: xi and b equal the engine's expressions to
    the rounding of both evaluations (relative to 1 + |value|) at 20 random states and random jets
    (the yaw output, atan2, is refused and stays symbolic)."""
    layer = lin.layers[layer_index]
    states = lin.system.states
    supported = [j for j in range(len(layer.xi)) if "atan2" not in str(layer.xi[j][0])]
    assert supported == ([0] if layer_index == 0 else [0, 1])
    prog = taylor_program(layer.drift, states, [layer.xi[j][0] for j in supported],
                          [layer.relative_degrees[j] for j in supported], available=lin.signal_orders)
    exprs = [e for j in supported for e in (*layer.xi[j], layer.b[j])]
    fn = prog.python_function()
    sym = generate_python(exprs, list(states) + sorted(
        {s for e in exprs for s in e.free_symbols if s not in states}, key=str))
    rng = np.random.default_rng(7 + layer_index)
    X = random_states(rng, 20)
    # tol: both programs' operations (57; 13,669 for layer 1), condition 10: 1.7e-13; 2.6e-12
    tol = roundoff(prog.n_operations + sym.n_operations, condition=10)
    for xs in X:
        vals = {str(s): v for s, v in zip(states, xs)}
        vals.update({a: rng.uniform(-2, 2) for a in set(prog.arg_names) | set(sym.arg_names) if a not in vals})
        got = np.array(fn(*[vals[a] for a in prog.arg_names]))
        expect = np.array(sym.scalar(*[vals[a] for a in sym.arg_names]))
        assert np.max(np.abs(got - expect) / (1 + np.abs(expect))) < tol
    # and the program is a fraction of the symbolic chains
    assert prog.n_operations < 0.2 * sym.n_operations or layer_index == 0


def test_compiled_kernel_of_a_trigonometric_system():
    """A pendulum-like system with two inputs, theta'' = -sin(theta) + cos(phi) u1, phi'' = u2,
    outputs theta - x_d and phi - y_d through the engine: the compiled kernel (Taylor mode with
    sin and cos, vector lanes) equals the generated Python of the symbolic chains to their rounding."""
    def fields(xs):
        th, om, ph, w = xs
        return [om, -se.sin(th), w, 0], [[0, se.cos(ph), 0, 0], [0, 0, 0, 1]]

    system = ControlAffineSystem.from_fields("pend", ["th", "om", "ph", "w"], ["u1", "u2"], fields)
    layer = hl.Layer((system.states[0] - signal("x_d"), system.states[2] - signal("y_d")), ("u1", "u2"))
    lin = hl.linearize(system, [layer])
    ref = hl.Saddle(7.0)
    c = hl.LinearizingController(lin, ref, backend="compiled")
    p = hl.LinearizingController(lin, ref, backend="python")
    assert c.backend == "compiled"
    rng = np.random.default_rng(11)
    X = rng.uniform(-1.2, 1.2, (21, 4))
    t = rng.uniform(0, 7, 21)
    Up = np.array([p(ti, xi) for ti, xi in zip(t, X)])
    Uc = c(t, X)
    # tol: the law two ways: kernel (21) + Python (14) + the Saddle's jet (~20) ops, LAW_CONDITION: 1.6e-12
    assert np.max(np.abs(Uc - Up) / (1 + np.abs(Up))) < roundoff(c.kernel_operations + p.n_operations + 20,
                                                                 condition=LAW_CONDITION)
    np.testing.assert_array_equal(Uc, np.array([c(ti, xi) for ti, xi in zip(t, X)]))
