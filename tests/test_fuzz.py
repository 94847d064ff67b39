"""Property tests (Hypothesis), seeded and bounded: about 10,500 generated cases in all."""
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st

import hierlin as hl
from hierlin.quadload.analytic import output_jets
from hierlin.quadload.flatness import flat_to_state

FUZZ = dict(deadline=None, derandomize=True, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

_MODEL = hl.QuadLoad()
_CTRL = hl.HierarchicalController(_MODEL, hl.Saddle(7.0))
_CTRL_PY = hl.HierarchicalController(_MODEL, hl.Saddle(7.0), backend="python")

unit = st.floats(-1, 1, allow_nan=False)
vec3 = st.lists(st.floats(-3, 3, allow_nan=False), min_size=3, max_size=3)


@st.composite
def valid_states(draw, tilt=1.0):
    q = np.array([1.0, 0, 0, 0]) + tilt * np.array(draw(st.lists(unit, min_size=4, max_size=4)))
    assume(np.linalg.norm(q) > 0.1)
    q /= np.linalg.norm(q)
    p = np.array([0, 0, -1.0]) + tilt * np.array(draw(st.lists(unit, min_size=3, max_size=3)))
    assume(np.linalg.norm(p) > 0.1)
    p /= np.linalg.norm(p)
    w = np.array(draw(vec3))
    w -= (w @ p) * p
    x = np.concatenate([q, draw(vec3), draw(vec3), draw(vec3), p, w])
    return x


@st.composite
def params(draw):
    J = draw(st.lists(st.floats(1e-4, 1e-1), min_size=3, max_size=3))
    return hl.QuadLoadParams(m_B=draw(st.floats(0.05, 5)), m_L=draw(st.floats(0.01, 5)),
                             J_B=tuple(J), l=draw(st.floats(0.1, 5)))


@settings(max_examples=3000, **FUZZ)
@given(x=valid_states(), u=st.lists(st.floats(-50, 50), min_size=4, max_size=4), P=params())
def test_dynamics_preserve_the_manifold_to_first_order(x, u, P):
    xd = hl.QuadLoad(P).dynamics(x, u)
    scale = 1 + np.abs(xd).max()
    assert np.all(np.isfinite(xd))
    assert abs(x[0:4] @ xd[0:4]) <= 1e-12 * scale
    assert abs(x[13:16] @ xd[13:16]) <= 1e-12 * scale
    assert abs(xd[13:16] @ x[16:19] + x[13:16] @ xd[16:19]) <= 1e-12 * scale


@settings(max_examples=3000, **FUZZ)
@given(x=valid_states(), t=st.floats(0, 100))
def test_controller_is_finite_or_refuses(x, t):
    try:
        u = _CTRL(t, x)
    except hl.SingularStateError as exc:
        assert exc.which and exc.state is not None
        return
    assert u.shape == (4,) and np.all(np.isfinite(u))


@settings(max_examples=300, **FUZZ)
@given(xs=st.lists(valid_states(tilt=0.4), min_size=1, max_size=8), t=st.floats(0, 20))
def test_batched_equals_looped_compiled_and_python(xs, t):
    X = np.array(xs)
    try:
        looped = np.array([_CTRL_PY(t, x) for x in X])
    except hl.SingularStateError:
        with pytest.raises(hl.SingularStateError):
            _CTRL(t, X)
        return
    np.testing.assert_array_equal(_CTRL(t, X), np.array([_CTRL(t, x) for x in X]))
    np.testing.assert_allclose(_CTRL(t, X), looped, rtol=1e-9, atol=1e-9)


@settings(max_examples=1500, **FUZZ)
@given(x=valid_states(tilt=0.3), t=st.floats(0, 14))
def test_flatness_round_trip(x, t):
    """state -> (xi from the controller) -> flat outputs x_L^(0..6), psi^(0..2) -> state.

    The closed loop's outputs satisfy h^(k) = e1^T (A + BF)^k xi, so the flatness map must
    return the state that produced xi (on the branch f > 0, R(3,3) > 0)."""
    try:
        d = _CTRL_PY.diagnostics(t, x)
    except hl.SingularStateError:
        return
    R = np.array(hl.quat_to_rot(*x[0:4]))
    assume(d.u[0] > 0.05 and R[2, 2] > 0.1 and abs(x[15]) > 0.1)
    ref = _CTRL.reference.derivatives(t, 6)
    flat = ref.copy()
    for i, col in enumerate((2, 0, 1, 3)):
        flat[:, col] += output_jets(_CTRL.closed_loop[i], d.xi[i][None, :], 6)[0]
    try:
        fs = flat_to_state(flat[:, 0:3], flat[0:3, 3])
    except hl.SingularStateError:
        return
    y = fs.x.copy()
    if y[0] * x[0] < 0:
        y[0:4] *= -1
    scale = 1 + np.abs(x)
    assert np.max(np.abs(y - x) / scale) <= 1e-7
    assert np.max(np.abs(fs.u - d.u) / (1 + np.abs(d.u))) <= 1e-6


garbage = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=40).map(np.array),
    st.lists(st.floats(-1e300, 1e300), min_size=19, max_size=19).map(np.array),
    st.integers(0, 5).flatmap(lambda n: st.lists(st.lists(st.floats(allow_nan=True), min_size=19, max_size=19),
                                                 min_size=n, max_size=n)).map(np.array),
    st.lists(st.text(max_size=3), min_size=19, max_size=19).map(np.array),
    st.none(), st.text(max_size=5), st.integers(),
)


@settings(max_examples=2500, **FUZZ)
@given(x=garbage, t=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2), st.none()))
def test_garbage_gets_the_packages_errors_only(x, t):
    for call in (lambda: _CTRL(t, x), lambda: _MODEL.dynamics(x, np.zeros(4)),
                 lambda: _CTRL.diagnostics(t, x)):
        try:
            out = call()
        except hl.HierlinError:
            continue
        assert np.all(np.isfinite(out.u if hasattr(out, "u") else out))
