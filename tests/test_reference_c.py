"""Every shipped reference has a C form (hierlin.references.c_form, evaluated by
hierlin/codegen/reference.c): the C jet equals ``Reference.derivatives``, directly, through the
compiled controller (the jet computed in C against the jet passed in from Python), through the
exported C99 and in the compiled closed loop.

Tolerances. The sinusoid kinds (Saddle, Circle, FigureEight) evaluate d^k/dt^k A cos(w t + phi)
as A w^k (+-cos or +-sin)(w t + phi) where Python evaluates A w^k cos(w t + phi + k pi/2): the
two differ by the rounding of the argument, about eps |w t| relative to A w^k (w^k also by a
few ulps, powers against products), so at |t| <= 40 s below 1e-13 of the column's scale
(measured: 8e-15); 1e-12 is asserted. The piecewise polynomials (Step, Waypoints) are evaluated
by Horner's rule with the same operations in the same order in Python and in C (measured: equal
bit for bit), but an evaluator need not be: what is asserted is the rounding error any
evaluation of these coefficients carries, a few eps times the polynomial's absolute magnitude
A_k(t) = sum_j |c_j| j!/(j-k)! |tau|^(j-k) / h^k (both measured against exact rational
evaluation: <= 7e-16 A_k), which for a rest-to-rest polynomial of degree 13 is up to 5e5 times
the column's largest value (its terms cancel): |C - Python| <= 1e-12 A_k(t); outside the knots
the derivatives >= 1 are exactly zero in both.
"""
import ctypes
import math
import subprocess

import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen.abi import KernelStatus
from hierlin.codegen.build import compiler
from hierlin.codegen.c_kernel import export_c99, reference_c_source
from hierlin.references.c_form import ReferenceKind
from conftest import random_states
from tolerances import LAW_ROUNDOFF, two_runs_ode_bound

WP = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 1.0, 1.0, 0.5], [4.0, 0.0, 0.5, 1.0], [5.0, -1.0, 0.0, 0.2],
               [3.0, -2.0, 1.0, -0.4]])
WP_TIMES = (0.0, 1.5, 3.5, 4.0, 6.0)
REFS = {
    "Saddle": hl.Saddle(6.5, 2.5, 1.5, 3.0),
    "Hover": hl.Hover((0.5, -1.0, 2.0), 0.3),
    "Circle": hl.Circle(6.0, 1.5, (1.0, 2.0), 3.0, 0.4),
    "FigureEight": hl.FigureEight(9.0, 2.5, 1.0, 0.5, -0.3),
    "Step": hl.Step((0.0, 0.0, 0.0), (1.0, 2.0, 0.5), 2.5, 2.0, 0.7),
    "Waypoints": hl.Waypoints(WP, WP_TIMES),
}
KINDS = {"Saddle": ReferenceKind.SADDLE, "Hover": ReferenceKind.HOVER, "Circle": ReferenceKind.SINUSOIDS,
         "FigureEight": ReferenceKind.SINUSOIDS, "Step": ReferenceKind.PIECEWISE_POLYNOMIAL,
         "Waypoints": ReferenceKind.PIECEWISE_POLYNOMIAL}
# knots (Step: t0 and t0 + duration), before the start, after the end and in between
KNOTS = {"Step": (2.5, 4.5), "Waypoints": WP_TIMES}
TIMES = np.concatenate([np.linspace(-3.0, 40.0, 1001), [0.0, 2.5, 4.5, *WP_TIMES, -1e-9, 6.0 + 1e-9, 4.5 - 1e-12]])


@pytest.fixture(scope="module")
def jet_lib(tmp_path_factory):
    """The C of hl_reference alone (the text the extension and the export include), compiled as
    strict C99 with a non-static wrapper."""
    folder = tmp_path_factory.mktemp("jet")
    src = folder / "jet.c"
    src.write_text("#include <math.h>\n" + reference_c_source("tj") + "\n"
                   "void tj_jet(int kind, const double *rp, double t, int K, double *ref);\n"
                   "void tj_jet(int kind, const double *rp, double t, int K, double *ref)\n"
                   "{ tj_reference(kind, rp, t, K, ref); }\n")
    so = folder / "libjet.so"
    subprocess.run([compiler(), "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC",
                    "-shared", str(src), "-o", str(so), "-lm"], check=True, capture_output=True)
    lib = ctypes.CDLL(str(so))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.tj_jet.argtypes = [ctypes.c_int, dp, ctypes.c_double, ctypes.c_int, dp]
    lib.tj_jet.restype = None

    def jet(ref, t, K):
        kind, rp = ref.c_form()
        rp = np.ascontiguousarray(rp, dtype=float)
        out = np.empty((len(t), K + 1, 4))
        buf = np.empty(4 * (K + 1))
        for i, ti in enumerate(t):
            lib.tj_jet(kind, rp.ctypes.data_as(dp), float(ti), K, buf.ctypes.data_as(dp))
            out[i] = buf.reshape(K + 1, 4)
        return out

    return jet


def _tolerance_scale(ref, t, K):
    """Per time, order and column: the scale the rounding of either evaluation is relative to
    (see the module docstring)."""
    kind, rp = ref.c_form()
    if kind != ReferenceKind.PIECEWISE_POLYNOMIAL:
        return np.broadcast_to(np.abs(ref.derivatives(t, K)).max(axis=0), (len(t), K + 1, 4))
    shift, n, nc = rp[0], int(rp[1]), int(rp[2])
    knots = rp[3:4 + n]
    coeffs = rp[4 + n:].reshape(4, n, nc)
    tc = np.clip(t - shift, knots[0], knots[-1])
    i = np.clip(np.searchsorted(knots, tc, side="right") - 1, 0, n - 1)
    h = knots[i + 1] - knots[i]
    tau = (tc - knots[i]) / h
    A = np.zeros((len(t), K + 1, 4))
    for k in range(K + 1):
        for j in range(k, nc):
            A[:, k, :] += (np.abs(coeffs[:, i, j]).T * math.perm(j, k) * tau[:, None] ** (j - k)) / h[:, None] ** k
    return A


def test_every_shipped_reference_has_its_kind():
    for name, ref in REFS.items():
        kind, rp = ref.c_form()
        assert kind == KINDS[name] and rp.dtype == float and np.all(np.isfinite(rp)), name


def test_a_reference_without_c_form():
    """A user's reference has none; a subclass that brings its own derivatives loses its parent's
    C form (it would describe other numbers); one that only adds methods keeps it."""

    class Mine(hl.Reference):
        def derivatives(self, t, order):
            return np.zeros(np.shape(t) + (order + 1, 4))

    class Twisted(hl.Saddle):
        def derivatives(self, t, order):
            return 2.0 * super().derivatives(t, order)

    class Named(hl.Saddle):
        def label(self):
            return "saddle"

    assert Mine().c_form() is None and Twisted().c_form() is None
    assert Named().c_form()[0] == ReferenceKind.SADDLE


# issue 16's example: knot times chosen by optimization (not round numbers)
ISSUE16_WP = hl.Waypoints([[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]], total_time=8.0)
JET_REFS = {**REFS, "Waypoints, optimized times": ISSUE16_WP}
KNOTS["Waypoints, optimized times"] = ISSUE16_WP.times


@pytest.mark.parametrize("name", JET_REFS)
def test_c_jet_equals_derivatives(jet_lib, name):
    """At 1000 times from -3 s to 40 s, at the knots, just before the start and after the end:
    orders 0..8 (the law uses 6), and for the polynomials up to 15 (beyond degree 13: zeros)."""
    ref = JET_REFS[name]
    K = 15 if name in KNOTS else 8
    ts = np.concatenate([TIMES, KNOTS.get(name, ())])    # and at its own knots
    P = ref.derivatives(ts, K)
    C = jet_lib(ref, ts, K)
    scale = _tolerance_scale(ref, ts, K)
    err = np.abs(C - P)
    # tol: the module docstring: the sinusoids' argument rounded two ways, 2 eps |w t + phi + k pi / 2| <=
    # 2 eps (1.93 x 40 + 4.5 pi) = 4e-14 of A w^k (the Saddle's 2 w at t = 40 s, orders k <= 8), and w^k by
    # k ulps: 4.2e-14 of the column's scale; the polynomials, a few eps of A_k (measured <= 7e-16 A_k); 1e-12
    # kept, looser. 1e-300: 0 <= 0 where the scale is 0 (a constant column's derivatives, past the degree)
    assert np.all(err <= 1e-12 * scale + 1e-300), (name, np.max(err / np.maximum(scale, 1e-300)))
    if name in KNOTS:
        lo, hi = KNOTS[name][0], KNOTS[name][-1]
        outside = (ts < lo) | (ts > hi)
        assert np.all(C[outside, 1:] == 0.0) and np.all(P[outside, 1:] == 0.0)
        np.testing.assert_array_equal(C[:, 14:], 0.0)


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(17)
    return np.ascontiguousarray(random_states(rng, 200, spread=0.2)), rng.uniform(-2.0, 12.0, 200)


@pytest.mark.parametrize("name", REFS)
def test_compiled_controller_evaluates_the_jet_in_c(model, states, name):
    """kernel.control with no jet (C evaluates the reference) against the same kernel given the
    jet from Python: the same status and u to LAW_ROUNDOFF relative to max(1, ‖u‖) (the law's
    evaluation from two roundings of its jet); the batch kernel likewise."""
    ref = REFS[name]
    c = hl.HierarchicalController(model, ref, backend="compiled")
    assert c.backend == "compiled" and int(c.reference.c_form()[0]) == KINDS[name]
    X, T = states
    u1, u2, d = np.empty(4), np.empty(4), np.empty(2)
    regular = 0
    for t, x in zip(T, X):
        rc1 = c.kernel_handle()[0].control(float(t), x, u1, d, c.kernel_handle()[1], 0, None)
        rc2 = c.kernel_handle()[0].control(float(t), x, u2, d, c.kernel_handle()[1], 0, np.ascontiguousarray(c.reference.derivatives(float(t), c.reference_order)))
        assert rc1 == rc2
        if rc1 == KernelStatus.OK:
            regular += 1
            assert np.linalg.norm(u1 - u2) <= LAW_ROUNDOFF * max(1.0, np.linalg.norm(u2)), (t, u1, u2)
    assert regular >= 150
    U1, U2 = np.empty((200, 4)), np.empty((200, 4))
    D = np.empty((200, 2))
    rc1 = c.kernel_handle()[0].control_batch(T, X, U1, D, c.kernel_handle()[1], 0, 1, None)
    rc2 = c.kernel_handle()[0].control_batch(T, X, U2, D, c.kernel_handle()[1], 0, 1, np.ascontiguousarray(c.reference.derivatives(T, c.reference_order)))
    assert rc1 == rc2
    ok = np.array([c.kernel_handle()[0].control(float(t), x, u1, d, c.kernel_handle()[1], 0, None) == 0 for t, x in zip(T, X)])
    assert np.all(np.linalg.norm(U1[ok] - U2[ok], axis=1) <= LAW_ROUNDOFF * np.maximum(1.0, np.linalg.norm(U2[ok], axis=1)))


@pytest.mark.parametrize("name", REFS)
def test_c99_export_of_every_reference(model, states, tmp_path, name):
    """The export bakes the reference's parameter vector in; compiled as strict C99 (warnings as
    errors) it gives the Python backend's u to LAW_ROUNDOFF relative to max(1, ‖u‖) (the law two
    ways)."""
    ref = REFS[name]
    p = hl.HierarchicalController(model, ref, backend="python")
    export_c99(p, tmp_path)
    so = tmp_path / "libhierlin.so"
    subprocess.run([compiler(), "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2", "-fPIC",
                    "-shared", str(tmp_path / "hierlin.c"), "-o", str(so), "-lm"], check=True, capture_output=True)
    f = ctypes.CDLL(str(so)).hierlin_control
    dp = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [ctypes.c_double, dp, dp, dp]
    f.restype = ctypes.c_int
    X, T = states
    u, diag = np.zeros(4), np.zeros(2)
    regular = 0
    for t, x in zip(T, X):
        rc = f(float(t), x.ctypes.data_as(dp), u.ctypes.data_as(dp), diag.ctypes.data_as(dp))
        try:
            d = p.diagnostics(float(t), x)
        except hl.SingularStateError:
            assert rc != 0
            continue
        assert rc == 0
        regular += 1
        assert np.linalg.norm(u - d.u) <= LAW_ROUNDOFF * max(1.0, np.linalg.norm(d.u)), (t, u, d.u)
    assert regular >= 150
    assert f"Reference: {name} (C form of kind {int(KINDS[name])}" in (tmp_path / "hierlin.c").read_text()


def test_c99_export_refuses_a_reference_without_c_form(model, tmp_path):
    class Mine(hl.Reference):
        def derivatives(self, t, order):
            return hl.Saddle().derivatives(t, order)

    p = hl.HierarchicalController(model, Mine(), backend="python")
    with pytest.raises(hl.InvalidInputError, match="Mine has no C form"):
        export_c99(p, tmp_path)


def test_compiled_closed_loop_tracks_a_circle(model):
    """The compiled DOP853 loop evaluates the Circle in C (it tracked the origin before): the
    trajectory of SciPy's DOP853 around the Python backend (its jet from Circle.derivatives), to
    the two runs' integration bounds (tolerances.two_runs_ode_bound); tracking the origin instead
    is off by the circle's radius, 1 m."""
    ref = hl.Circle(8.0, 1.0, (0.5, -0.5), 1.0, 0.2)
    c = hl.HierarchicalController(model, ref, backend="compiled")
    p = hl.HierarchicalController(model, ref, backend="python")
    x0 = hl.hover_state(ref(0.0)[:3], 0.2)
    x0[7] += 0.1
    res_c = hl.simulate(model, c, x0, t_end=4.0, integrator="compiled")
    res_p = hl.simulate(model, p, x0, t_end=4.0)
    assert res_c.status is hl.Status.COMPLETED and res_p.status is hl.Status.COMPLETED
    assert res_c.n_steps == res_p.n_steps
    assert res_c.t[-1] == res_p.t[-1] == 4.0
    assert np.abs(res_c.x[-1] - res_p.x[-1]).max() <= two_runs_ode_bound(res_c, res_p)   # measured: 5e-15


def test_compiled_closed_loop_refuses_kind_0(model):
    """kernel.simulate never runs without the reference in C: a ctx of kind 0 raises, and a
    one-state call without a jet returns NO_REFERENCE (it never tracks zeros)."""

    class Mine(hl.Reference):
        def derivatives(self, t, order):
            return hl.Circle().derivatives(t, order)

    c = hl.HierarchicalController(model, Mine(), backend="compiled")
    assert c.reference.c_form() is None and c.kernel_handle()[1][0] == 0  # ctx[0]: the kind
    x0 = hl.hover_state(np.array([2.0, 0.0, 0.0]))
    T, X = np.empty(10), np.empty((10, 19))
    with pytest.raises(ValueError, match="no C form"):
        c.kernel_handle()[0].simulate(x0, 1.0, 1e-8, 1e-10, 1e300, 1e-3, c.kernel_handle()[1], T, X, 10, 1e-6,
                                      1e-6, np.empty(0), np.empty((0, 19)))
    u, d = np.empty(4), np.empty(2)
    assert c.kernel_handle()[0].control(0.0, x0, u, d, c.kernel_handle()[1], 0, None) == KernelStatus.NO_REFERENCE
    # the law two ways (the kernel given Python's jet, the generated Python): LAW_ROUNDOFF of max(1, |u|)
    np.testing.assert_allclose(c(0.3, x0), hl.HierarchicalController(model, hl.Circle(), backend="python")(0.3, x0),
                               rtol=LAW_ROUNDOFF, atol=LAW_ROUNDOFF)
