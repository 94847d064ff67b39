"""Property tests (Hypothesis), seeded and bounded: 3,800 generated cases in all under
``HIERLIN_FUZZ=thorough``, 760 in the default budget (tests/fuzzing.py)."""
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st
from fuzzing import examples

import hierlin as hl

# the fuzz draws vehicles outside the plausible envelope on purpose (they warn, and are allowed)
pytestmark = pytest.mark.filterwarnings("ignore::hierlin.errors.PlausibilityWarning")
from hierlin.quadload.analytic import output_jets
from hierlin.quadload.flatness import flat_to_state
from tolerances import LAW_ROUNDOFF, roundoff

FUZZ = dict(deadline=None, derandomize=True, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

#: the cases of the two tests that count their branches (fuzzing.examples: the budget)
N_BATCHES, N_GARBAGE = examples(300), examples(1000)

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


@settings(max_examples=examples(1000), **FUZZ)
@given(x=valid_states(), u=st.lists(st.floats(-50, 50), min_size=4, max_size=4), P=params())
def test_dynamics_preserve_the_manifold_to_first_order(x, u, P):
    xd = hl.QuadLoad(P).dynamics(x, u)
    scale = 1 + np.abs(xd).max()
    assert np.all(np.isfinite(xd))
    # ~20 operations cancelling terms up to 10 times the scale (as tests/test_model.py), and p . omega' =
    # -f p . (p x R e3) / (m_B l) cancels terms of f / (m_B l) where the scale holds v_L' ~ f / m: condition
    # m / (m_B l) when that is larger (up to 1e3 for the drawn vehicles)
    tol = roundoff(20, condition=max(10.0, P.m_total / (P.m_B * P.l))) * scale
    assert abs(x[0:4] @ xd[0:4]) <= tol
    assert abs(x[13:16] @ xd[13:16]) <= tol
    assert abs(xd[13:16] @ x[16:19] + x[13:16] @ xd[16:19]) <= tol


@settings(max_examples=examples(1000), **FUZZ)
@given(x=valid_states(), t=st.floats(0, 100))
def test_controller_is_finite_or_refuses(x, t):
    try:
        u = _CTRL(t, x)
    except hl.SingularStateError as exc:
        assert exc.which and exc.state is not None
        return
    assert u.shape == (4,) and np.all(np.isfinite(u))


@st.composite
def horizontal_cable(draw, x):
    """x with the cable horizontal (p3 = 0 exactly, omega kept orthogonal): beta1 = 0, singular
    on both backends."""
    a = draw(st.floats(0, 2 * np.pi))
    x = x.copy()
    x[13:16] = [np.cos(a), np.sin(a), 0.0]
    w = x[16:19]
    x[16:19] = w - (w @ x[13:16]) * x[13:16]
    return x


#: ‖u_compiled - u_python‖ / max(1, ‖u_python‖) (batched compiled against looped Python) and
#: the vectorized generated Python against the looped one: the law evaluated two ways, so its
#: rounding, tolerances.LAW_ROUNDOFF (roundoff(LAW_OPERATIONS, condition=LAW_CONDITION) = 1.4e-11,
#: rounded up). Measured on this strategy's states in three runs of 3,000 random examples (about
#: 24,000 regular rows): median 4e-16, 99th percentile 2e-14 to 5e-14, maximum 2.6e-13, 4.6e-12
#: and 8.7e-12 (a heavy tail: the Taylor-mode and the symbolic chains round differently, and u
#: amplifies xi's rounding at fast-turning states); vectorized against looped: maximum 1.2e-14
#: to 4.8e-14. (The bounds were 2e-11 and 2e-13 before: 2.3 and 4 times the largest measured.)
BATCH_RTOL = LAW_ROUNDOFF
VECTOR_RTOL = LAW_ROUNDOFF


def test_batched_equals_looped_compiled_and_python():
    """Batches of 1 to 8 valid states, some with a singular row (the cable horizontal, beta1 = 0)
    at a drawn place: a batch with a singular row is refused by both backends, naming its first
    singular row; a regular batch gives, on the compiled backend, the same bits as the compiled
    backend state by state and the looped Python backend's u to BATCH_RTOL (in the norm of u,
    relative to max(1, ‖u‖); was 1e-9 elementwise), and the vectorized Python backend that u to
    VECTOR_RTOL.
    Both branches must run often (they are counted)."""
    seen = {"singular": 0, "regular": 0}

    @settings(max_examples=examples(300), **FUZZ)
    @given(xs=st.lists(valid_states(tilt=0.4), min_size=1, max_size=8),
           singular=st.lists(st.integers(0, 7), max_size=2), data=st.data(), t=st.floats(0, 20))
    def check(xs, singular, data, t):
        X = np.array(xs)
        for i in singular:
            if i < len(X):
                X[i] = data.draw(horizontal_cable(X[i]))
        looped, first_bad = [], None
        for k, x in enumerate(X):
            try:
                looped.append(_CTRL_PY(t, x))
            except hl.SingularStateError:
                first_bad = k  # the first singular row: the rows after it are not compared
                break
        if first_bad is not None:
            seen["singular"] += 1
            for ctrl in (_CTRL, _CTRL_PY):
                with pytest.raises(hl.SingularStateError) as info:
                    ctrl(t, X)
                np.testing.assert_array_equal(info.value.state, X[first_bad])
            return
        seen["regular"] += 1
        Uc = _CTRL(t, X)
        np.testing.assert_array_equal(Uc, np.array([_CTRL(t, x) for x in X]))
        Up = np.array(looped)
        assert np.all(np.linalg.norm(Uc - Up, axis=1) <= BATCH_RTOL * np.maximum(1.0, np.linalg.norm(Up, axis=1)))
        Ub = _CTRL_PY(t, X)  # the vectorized generated Python, too
        assert np.all(np.linalg.norm(Ub - Up, axis=1) <= VECTOR_RTOL * np.maximum(1.0, np.linalg.norm(Up, axis=1)))

    assert _CTRL.backend == "compiled"
    check()
    # both branches run often: measured 59 to 68 singular batches of 300 and 21 of 60 (derandomized,
    # yet the count moves with what else the process collected), so at least 2 in 15 of each
    assert seen["singular"] >= 2 * N_BATCHES // 15 and seen["regular"] >= 2 * N_BATCHES // 15, seen


@settings(max_examples=examples(500), **FUZZ)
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
    # xi is the law's (LAW_ROUNDOFF), the jets exact polynomials in it; flat_to_state divides them by the
    # tension (p from a_L + g e3 = -T p / m_L) and by the thrust (R e3 from f R e3), and Omega takes their
    # derivatives up to the 5th jet: three such levels, condition max(1, m g / f, m_L g / T)^3 (measured:
    # at most 1e-13 times it over 8,000 random states, 1.5e-15 typically)
    P = _MODEL.params
    kappa = max(1.0, P.m_total * P.g / d.u[0], P.m_L * P.g / abs(float(_MODEL.tension(x, d.u)))) ** 3
    assert np.max(np.abs(y - x) / scale) <= LAW_ROUNDOFF * kappa
    assert np.max(np.abs(fs.u - d.u) / (1 + np.abs(d.u))) <= 1e-6


garbage = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=40).map(np.array),
    st.lists(st.floats(-1e300, 1e300), min_size=19, max_size=19).map(np.array),
    st.integers(0, 5).flatmap(lambda n: st.lists(st.lists(st.floats(allow_nan=True), min_size=19, max_size=19),
                                                 min_size=n, max_size=n)).map(np.array),
    st.lists(st.text(max_size=3), min_size=19, max_size=19).map(np.array),
    st.none(), st.text(max_size=5), st.integers(),
)
#: and inputs that are valid: single states and batches (the empty batch included)
valid_x = st.one_of(valid_states(), st.lists(valid_states(), min_size=0, max_size=5).map(
    lambda xs: np.array(xs).reshape(len(xs), 19)))
valid_t = st.floats(0, 100)


def test_garbage_gets_the_packages_errors_only():
    """Garbage and valid inputs, mixed: every call either raises a HierlinError or returns
    finite numbers of the right shape. Both branches must run often (they are counted)."""
    seen = {"error": 0, "output": 0}

    @settings(max_examples=N_GARBAGE, **FUZZ)
    @given(x=st.one_of(garbage, valid_x),
           t=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2), st.none(), valid_t))
    def check(x, t):
        for call, shape in ((lambda: _CTRL(t, x), (4,)), (lambda: _MODEL.dynamics(x, np.zeros(4)), (19,)),
                            (lambda: _CTRL.diagnostics(t, x).u, (4,))):
            try:
                out = call()
            except hl.HierlinError:
                seen["error"] += 1
                continue
            seen["output"] += 1
            out = np.asarray(out)
            assert out.dtype == np.float64 and out.shape[-1:] == shape
            assert out.shape[:-1] == np.shape(x)[:-1]
            assert np.all(np.isfinite(out))

    check()
    # each branch often: 1,000 examples of 3 calls gave 458 outputs with this file alone and 350 with any other test
    # file collected beside it (test_conditions, test_scenario), the rest errors: a dependence on what else is
    # imported, not yet explained
    assert seen["output"] >= N_GARBAGE // 5 and seen["error"] >= N_GARBAGE // 5, seen
