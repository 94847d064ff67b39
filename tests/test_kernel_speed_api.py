"""The faster controller kernel (docs/speed.md, section 6): ``control_unchecked(..., out=)``,
the batch kernel's vector reference jets, state checks and atan2, the sin/cos/atan2 of the
generated C, and the loop event its ulp-level change exposed (a step past a monitor's zero).

What is exact and what has a tolerance:
* batched against looped, and ``out=`` against a new array: the same IEEE operations in the
  same order, so equal bit for bit (``assert_array_equal``);
* the C's sin/cos and atan2 against libm (Python's math module): Cephes' polynomials, whose
  documented peak error is about 2 ulp; asserted: 2 ulp of 1 (4.4e-16) absolute for sin/cos on
  |x| <= 1e8 (both are bounded by 1 there, and near a zero of sin the absolute error is what the
  argument's rounding permits), 3 ulp of the result for atan2 (Cephes' 1.9e-16 relative, plus
  half an ulp for y / x and the final addition), and equality, sign of zero included, where
  both hand over to libm (NaN, Inf, |x| > 1e8, atan2 of two zeros).
"""
import ctypes
import math
import subprocess

import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen.build import compiler
from hierlin.codegen.c_kernel import atan2_source, reference_c_source
from hierlin.sim.events import Watch
from conftest import random_states
from tolerances import EPS, LAW_ROUNDOFF

WP = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 1.0, 1.0, 0.5], [4.0, 0.0, 0.5, 1.0]])
REFS = {
    "Saddle": hl.Saddle(7.0),
    "Hover": hl.Hover((0.5, -1.0, 2.0), 0.3),
    "Circle": hl.Circle(6.0, 1.5, (1.0, 2.0), 3.0, 0.4),
    "FigureEight": hl.FigureEight(9.0, 2.5, 1.0, 0.5, -0.3),
    "Step": hl.Step((0.0, 0.0, 0.0), (1.0, 2.0, 0.5), 2.5, 2.0, 0.7),
    "Waypoints": hl.Waypoints(WP, (0.0, 1.5, 3.5)),
}


@pytest.fixture(scope="module")
def pair(model):
    ref = REFS["Saddle"]
    return (hl.HierarchicalController(model, ref, backend="compiled"),
            hl.HierarchicalController(model, ref, backend="python"))


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(14)
    return rng.uniform(-20.0, 20.0, 61), random_states(rng, 61)


# ---------------------------------------------------------------- control_unchecked(out=)

@pytest.mark.parametrize("backend", [0, 1])
def test_out_receives_the_same_bits_and_is_returned(pair, states, backend):
    c = pair[backend]
    t, X = states
    for ti, xi in zip(t, X):
        x_before = xi.copy()
        u = c.control_unchecked(float(ti), xi)
        out = np.full(4, np.nan)
        got = c.control_unchecked(float(ti), xi, out=out)
        assert got is out
        np.testing.assert_array_equal(out, u)
        np.testing.assert_array_equal(xi, x_before)  # the input is not changed


def test_out_backends_agree(pair, states):
    """The compiled and the Python backend through out=: the law's two evaluations, LAW_ROUNDOFF of
    max(1, ‖u‖)."""
    c, p = pair
    t, X = states
    for ti, xi in zip(t, X):
        uc, up = c.control_unchecked(float(ti), xi, out=np.empty(4)), p.control_unchecked(float(ti), xi, out=np.empty(4))
        assert np.linalg.norm(uc - up) <= LAW_ROUNDOFF * max(1.0, np.linalg.norm(up))


@pytest.mark.parametrize("backend", [0, 1])
def test_out_may_share_memory_with_x(pair, states, backend):
    """u is computed before out is written: out = x[:4] gives the u of the original x."""
    c = pair[backend]
    t, X = states
    x = X[3].copy()
    u = c.control_unchecked(float(t[3]), x.copy())
    got = c.control_unchecked(float(t[3]), x, out=x[:4])
    np.testing.assert_array_equal(got, u)
    np.testing.assert_array_equal(x[:4], u)
    np.testing.assert_array_equal(x[4:], X[3][4:])


def _read_only():
    a = np.zeros(4)
    a.flags.writeable = False
    return a


BAD_OUTS = {
    "shape (5,)": (lambda: np.zeros(5), "shape (5,)"),
    "shape (2, 2)": (lambda: np.zeros((2, 2)), "shape (2, 2)"),
    "shape (4, 1)": (lambda: np.zeros((4, 1)), "shape (4, 1)"),
    "float32": (lambda: np.zeros(4, dtype=np.float32), "dtype float32"),
    "int64": (lambda: np.zeros(4, dtype=np.int64), "dtype int64"),
    "strided": (lambda: np.zeros(8)[::2], "not C-contiguous"),
    "read-only": (_read_only, "read-only"),
    "list": (lambda: [0.0] * 4, "got list"),
}


@pytest.mark.parametrize("backend", [0, 1])
@pytest.mark.parametrize("case", BAD_OUTS)
def test_bad_out_is_refused_by_name(pair, states, backend, case):
    make, says = BAD_OUTS[case]
    out = make()
    before = np.array(out, copy=True)
    t, X = states
    x = X[0].copy()
    with pytest.raises(hl.InvalidInputError, match="out must be a writable, C-contiguous float64") as exc:
        pair[backend].control_unchecked(float(t[0]), x, out=out)
    assert says in str(exc.value) and "numpy.empty(4)" in str(exc.value)
    np.testing.assert_array_equal(np.asarray(out), before)
    np.testing.assert_array_equal(x, X[0])


@pytest.mark.parametrize("backend", [0, 1])
def test_a_refusal_leaves_out_untouched(pair, backend):
    x = hl.paper_initial_state()
    x[13:16] = [1.0, 0.0, 0.0]   # the cable horizontal: the decoupling matrix is singular
    out = np.full(4, 7.0)
    with pytest.raises(hl.SingularStateError):
        pair[backend].control_unchecked(0.0, x, out=out)
    np.testing.assert_array_equal(out, np.full(4, 7.0))


# ---------------------------------------------------------------- batches, bit for bit

@pytest.mark.parametrize("name", REFS)
def test_batched_equals_looped_for_every_reference_kind(model, name):
    """The vector jets (Saddle, sinusoids, Hover) and the lane-by-lane ones (piecewise
    polynomials) against the one-state kernel, with a time per state (negative, large, beyond
    the 1e8 rad where sin/cos hand over to libm) and with one shared time; 61 states, so the
    last block has padding lanes."""
    c = hl.HierarchicalController(model, REFS[name], backend="compiled")
    rng = np.random.default_rng(5)
    X = random_states(rng, 61)
    t = np.concatenate([rng.uniform(-30.0, 30.0, 50), [0.0, -0.0, 1e4, -1e6, 3e7, 1.2e8, -5e8, 1e9, 7.0, 3.5, 1.5]])
    U = c(t, X)
    assert c._ev.batch(t, X, check=True) is not None   # the batch kernel answered (no fallback)
    np.testing.assert_array_equal(U, np.array([c(float(ti), xi) for ti, xi in zip(t, X)]))
    np.testing.assert_array_equal(c.control_unchecked(float(t[7]), X[7]), U[7])
    for ts in (0.3, 1.2e8):
        np.testing.assert_array_equal(c(ts, X), np.array([c(ts, xi) for xi in X]))


def test_batch_state_checks_give_the_one_state_codes(pair):
    """The lanes' state checks (vector form) return the status the one-state check returns,
    for each kind of bad state at each lane of a block."""
    c = pair[0]
    module, ctx = c.kernel_handle()
    good = random_states(np.random.default_rng(8), 16)

    def spoil(x, how):
        x = x.copy()
        if how == "nan":
            x[9] = np.nan
        elif how == "inf":
            x[17] = -np.inf
        elif how == "huge":
            x[8] = 1e13
        elif how == "q":
            x[0:4] *= 1.001
        elif how == "p":
            x[13:16] *= 0.999
        elif how == "ortho":
            x[16:19] += 1e-3 * x[13:16]
        return x

    for how in ("nan", "inf", "huge", "q", "p", "ortho"):
        for lane in range(8):
            X = good.copy()
            X[8 + lane] = spoil(X[8 + lane], how)
            one = module.control(0.5, np.ascontiguousarray(X[8 + lane]), np.empty(4), np.empty(2), ctx, 1, None)
            rc, row = module.control_batch(np.array([0.5]), X, np.empty((16, 4)), np.empty((16, 2)), ctx, 1, 1,
                                           None, None)
            assert one < 0 and (rc, row) == (one, 8 + lane), (how, lane)


# ---------------------------------------------------------------- the C's sin, cos and atan2

@pytest.fixture(scope="module")
def cmath(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cmath")
    src = folder / "m.c"
    src.write_text("#include <math.h>\n" + reference_c_source("tm") + atan2_source() + "\n"
                   "void tm_sc(double x, double *s, double *c);\n"
                   "void tm_sc(double x, double *s, double *c) { tm_sincos(x, s, c); }\n"
                   "double tm_at(double y, double x);\n"
                   "double tm_at(double y, double x) { return hl_atan2(y, x); }\n")
    so = folder / "libm_.so"
    subprocess.run([compiler(), "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wno-unused-function",
                    "-O2", "-fPIC", "-shared", str(src), "-o", str(so), "-lm"], check=True, capture_output=True)
    lib = ctypes.CDLL(str(so))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.tm_sc.argtypes = [ctypes.c_double, dp, dp]
    lib.tm_at.argtypes = [ctypes.c_double, ctypes.c_double]
    lib.tm_at.restype = ctypes.c_double

    def sincos(x):
        s, c = ctypes.c_double(), ctypes.c_double()
        lib.tm_sc(x, ctypes.byref(s), ctypes.byref(c))
        return s.value, c.value

    return sincos, lib.tm_at


def _same(a, b):
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1.0, a) == math.copysign(1.0, b))


def test_sincos_against_libm(cmath):
    sincos, _ = cmath
    rng = np.random.default_rng(3)
    xs = np.concatenate([rng.uniform(-10, 10, 3000), rng.uniform(-1e8, 1e8, 1000),
                         np.arange(-40, 41) * (np.pi / 4), np.arange(-8, 9) * (np.pi / 2) + 1e-9, [0.0, -0.0, 1e-300]])
    worst = 0.0
    for x in xs:
        s, c = sincos(float(x))
        worst = max(worst, abs(s - math.sin(x)), abs(c - math.cos(x)))
    # Cephes' peak error about 2 ulp (module docstring) and libm's under 1: 3 ulp of a value in [-1, 1), where an
    # ulp is at most eps / 2: 1.5 eps, within 2 eps absolute (the 3-part reduction adds far less up to 1e8)
    assert worst <= 2 * EPS, worst
    for x in (1.5e8, -3e12, 1e300, math.inf, -math.inf, math.nan):   # libm's own
        s, c = sincos(x)
        if math.isinf(x):
            assert math.isnan(s) and math.isnan(c)
        else:
            assert _same(s, math.sin(x)) and _same(c, math.cos(x)), x


def test_atan2_against_libm(cmath):
    _, at = cmath
    rng = np.random.default_rng(4)
    y = np.concatenate([rng.uniform(-1, 1, 4000), rng.uniform(-1, 1, 500) * 1e-9, rng.uniform(-1e6, 1e6, 500)])
    x = np.concatenate([rng.uniform(-1, 1, 4000), rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500) * 1e-9])
    for yi, xi in zip(y, x):
        got, want = at(float(yi), float(xi)), math.atan2(yi, xi)
        assert abs(got - want) <= 3 * math.ulp(want), (yi, xi, got, want)
    # the reduction's boundaries (|q| = 0.66, tan(3 pi / 8)) and the axes
    for q in (0.66, np.nextafter(0.66, 1), 2.414213562373095, 2.4142135623730954, 1.0, 1e-300, 1e300):
        for sy, sx in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            got, want = at(sy * q, sx * 1.0), math.atan2(sy * q, sx * 1.0)
            assert abs(got - want) <= 3 * math.ulp(want), (q, sy, sx)
    specials = (0.0, -0.0, 1.0, -1.0, math.inf, -math.inf, math.nan)
    for yi in specials:
        for xi in specials:
            got, want = at(yi, xi), math.atan2(yi, xi)
            if yi == 0.0 or xi == 0.0 or not (math.isfinite(yi) and math.isfinite(xi)):
                assert _same(got, want), (yi, xi, got, want)


# ---------------------------------------------------------------- a step past a monitor's zero

@pytest.mark.parametrize("refuses_near_zero", [False, True])
def test_a_step_past_a_zero_reports_the_margin_met_first(model, pair, refuses_near_zero):
    """A step that jumps past a monitor's zero stops where |g| met the margin on the way (as a
    shorter step would), also when the controller refuses next to the zero (NaN monitors there,
    which made the zero's root search fall back to the step's end)."""
    watch = Watch(model, pair[0], singular_margin=1e-6)
    n = len(watch.specs)
    watch.g_start = np.ones(n)
    t_old, t_new = 1.0, 1.5

    def g(s):
        out = np.ones(n)
        out[0] = 1e-3 - 2e-3 * (s - t_old) / (t_new - t_old)
        if refuses_near_zero and abs(out[0]) < 1e-8:
            out[:] = np.nan
        return out

    stop = watch.check_step(t_old, t_new, g(t_old), g(t_new), np.zeros(19), locate=lambda s: (np.full(19, s), g(s)))
    t_margin = t_old + (1e-3 - 1e-6) / 2e-3 * (t_new - t_old)   # where g_0 = 1e-6 = margin * |g_start|
    assert stop is not None and stop.status is watch.specs[0].status
    # tol: brentq's bracket, xtol 1e-12 + rtol 1e-15 |t| (g is linear here); 1e-9 is the Watch's own window of
    # simultaneous events (sim/events.py), kept: an event found elsewhere is off by far more
    assert abs(stop.t - t_margin) <= 1e-9 and "below singular_margin" in stop.message
