"""The compiled baselines (hierlin.codegen.baseline_kernel) against the Python formulas of
hierlin.control.baselines, which stay the reference implementation.

Tolerance: |u_compiled - u_python| <= LAW_ROUNDOFF (1 + |u_python|) component by component (N,
N m). Both sides evaluate the same formulas in float64, in another order (CSE, the flatness map
on symbols against numpy's jets): rounding alone, the law's rounding (tests/tolerances.py:
LAW_OPERATIONS at LAW_CONDITION; the baselines' chains of a few hundred operations are within
it), measured at most ~1e-14 on these states (the bound was 1e-12 before); a wrong term, sign
or index gives errors of 1e-4 and more. States near the reference and far from it (random attitude,
swing, 10 m and 5 m/s off), at many times, single and batched.
"""

import numpy as np
import pytest
import symengine as se

import hierlin as hl
from hierlin.codegen import baseline_kernel as bk
from hierlin.codegen.build import KernelBuildError, compiler_available
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.flatness import flat_map, flat_reference, flat_to_state, reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.references.base import Reference
from hierlin.references.c_form import piecewise_polynomial_c_form
from hierlin.studies.factories import make_reference
from tolerances import LAW_ROUNDOFF, law_roundoff

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no C compiler: the compiled backend cannot be built")

RTOL = LAW_ROUNDOFF
REFERENCES = {"saddle": {"period": 6.5}, "hover": {"position": [0.5, -1.0, 1.0]},
              "circle": {"center": [1.0, 0.0]}, "figure8": {"size": 1.0}, "step": {"end": [2.0, 0.0, 0.0]},
              "waypoints": {"points": [[0, 0, 0], [1, 0, 0], [1, 1, 0]], "total_time": 6.0}}
LAWS = {"geometric": (hl.GeometricController, {}), "hover-lqr": (hl.HoverLQR, {}),
        "hover-lqr-ff": (hl.HoverLQR, {"feedforward": True})}
# a heavier vehicle with a full (non-diagonal) inertia: the vehicle is a runtime parameter
OTHER = QuadLoadParams(m_B=0.5, m_L=0.3, l=0.7, J_B=[[3e-3, 1e-4, 0.0], [1e-4, 4e-3, 2e-4], [0.0, 2e-4, 6e-3]])


def _pair(law, model, ref, **options):
    cls, fixed = LAWS[law]
    c = cls(model, ref, backend="compiled", **fixed, **options)
    p = cls(model, ref, backend="python", **fixed, **options)
    assert (c.backend, p.backend) == ("compiled", "python")
    return c, p


def _far_states(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    w = 3.0 * rng.normal(size=(n, 3))
    w -= np.sum(w * p, axis=1, keepdims=True) * p
    return np.concatenate([q, 5 * rng.normal(size=(n, 3)), 10 * rng.normal(size=(n, 3)), 5 * rng.normal(size=(n, 3)),
                           p, w], axis=1)


def _near_states(rng, ref, params, times):
    """The reference's state at each time, its load moved by a few cm, the cable swung a little."""
    X = []
    for t in times:
        x = reference_state(ref, t, params, offset=0.05 * rng.normal(size=3))
        x[4:7] += 0.1 * rng.normal(size=3)
        x[10:13] += 0.1 * rng.normal(size=3)
        p = x[13:16] + 0.05 * rng.normal(size=3)
        x[13:16] = p / np.linalg.norm(p)
        X.append(QuadLoad().project(x))
    return np.array(X)


def _assert_close(uc, up):
    err = np.abs(uc - up) / (1.0 + np.abs(up))
    assert np.all(np.isfinite(uc)) and err.max() <= RTOL, f"max scaled error {err.max():.3e}"


@pytest.mark.parametrize("ref_name", list(REFERENCES))
@pytest.mark.parametrize("law", list(LAWS))
def test_compiled_equals_python_on_every_reference(law, ref_name):
    rng = np.random.default_rng([7, list(LAWS).index(law), list(REFERENCES).index(ref_name)])
    model = QuadLoad()
    ref = make_reference(ref_name, **REFERENCES[ref_name])
    c, p = _pair(law, model, ref)
    times = rng.uniform(-1.0, 9.0, 40)
    X = np.concatenate([_near_states(rng, ref, model.params, times), _far_states(rng, 40)])
    T = np.concatenate([times, times])
    Up = np.array([p(t, x) for t, x in zip(T, X)])
    Uc = np.array([c(t, x) for t, x in zip(T, X)])
    _assert_close(Uc, Up)
    # batched: one time per state, and one time for all; equal to the loop bit for bit
    assert np.array_equal(c(T, X), Uc)
    _assert_close(c(T, X), p(T, X))
    assert np.array_equal(c(2.5, X), np.array([c(2.5, x) for x in X]))
    _assert_close(c(2.5, X), p(2.5, X))
    # the unchecked entry of the loops gives the same numbers
    assert np.array_equal(np.array([c.control_unchecked(float(t), x) for t, x in zip(T, X)]), Uc)


@pytest.mark.parametrize("law", list(LAWS))
def test_other_vehicle_and_other_gains(law):
    rng = np.random.default_rng([11, list(LAWS).index(law)])
    model = QuadLoad(OTHER)
    ref = hl.Saddle(6.0)
    options = ({"k_x": 3.0, "k_v": 2.5, "k_q": 4.0, "k_w": 1.5, "k_R": [1.0, 1.2, 0.8], "k_W": 0.1}
               if law == "geometric" else {"Q": np.linspace(1.0, 5.0, 16), "R": [2.0, 50.0, 60.0, 70.0]})
    c, p = _pair(law, model, ref, **options)
    times = rng.uniform(0.0, 6.0, 30)
    X = np.concatenate([_near_states(rng, ref, model.params, times), _far_states(rng, 30)])
    T = np.concatenate([times, times])
    _assert_close(c(T, X), p(T, X))
    # the defaults differ from these gains and this vehicle: the test would see a baked-in constant
    d = LAWS[law][0](QuadLoad(), ref, backend="compiled", **LAWS[law][1])
    assert np.max(np.abs(d(T, X) - c(T, X))) > 1e-3


def test_feedforward_lqr_is_the_flatness_input_on_the_reference():
    """Closed form: on the reference the feed-forward LQR's delta is zero, so u is the flatness
    input itself (its theta is the log of the identity)."""
    model = QuadLoad()
    ref = hl.Saddle(7.0)
    c = hl.HoverLQR(model, ref, feedforward=True, backend="compiled")
    for t in (0.0, 1.3, 4.9):
        fs = flat_reference(ref, t, model.params)
        # the flatness input in C and in NumPy, and delta = 0 up to their states' rounding: the law's rounding
        np.testing.assert_allclose(c(t, fs.x[0]), fs.u[0], rtol=0, atol=law_roundoff(fs.u[0]))


def test_expressions_take_the_flatness_map_from_its_owner():
    """The symbolic map printed to C is flatness.flat_map on symbols: evaluated at numbers it
    gives flat_to_state's input (an independent check of the symbolic evaluation)."""
    rng = np.random.default_rng(3)
    XL = rng.normal(size=(7, 3))
    PS = rng.normal(size=3)
    P = OTHER
    syms_xl = np.array([[se.Symbol(f"a{k}{c}") for c in range(3)] for k in range(7)], dtype=object)
    syms_ps = np.array([se.Symbol(f"b{k}") for k in range(3)], dtype=object)
    fj = flat_map(syms_xl, syms_ps, P.g, P.m_B, P.m_L, P.l, P.J)
    subs = {syms_xl[k, c]: XL[k, c] for k in range(7) for c in range(3)}
    subs.update({syms_ps[k]: PS[k] for k in range(3)})
    got = [float(se.sympify(np.asarray(fj.f.value()).item()).subs(subs))]
    got += [float(se.sympify(np.asarray(m).item()).subs(subs)) for m in fj.M]
    # the same map in SymEngine's doubles and in NumPy (another order): the law's relative rounding of each entry
    np.testing.assert_allclose(got, flat_to_state(XL, PS, P).u, rtol=LAW_ROUNDOFF)


class _NoCForm(Reference):
    """A user's reference: derivatives only, no C form."""

    def derivatives(self, t, order):
        t = np.asarray(t, dtype=float)
        D = np.zeros(t.shape + (order + 1, 4))
        D[..., 0, 0] = np.sin(t)
        for k in range(1, order + 1):
            D[..., k, 0] = np.sin(t + k * np.pi / 2)
        D[..., 0, 2] = 1.0
        return D


@pytest.mark.parametrize("law", list(LAWS))
def test_a_reference_without_c_form_falls_back_to_python(law):
    cls, fixed = LAWS[law]
    model = QuadLoad()
    ctrl = cls(model, _NoCForm(), **fixed)
    assert ctrl.backend == "python"
    x = reference_state(_NoCForm(), 0.3, model.params, offset=(0.1, 0.0, 0.0))
    assert np.all(np.isfinite(ctrl(0.3, x)))
    with pytest.raises(InvalidInputError, match=r"backend='compiled' needs a reference with a C form.*'auto' or 'python'"):
        cls(model, _NoCForm(), backend="compiled", **fixed)


def test_no_compiler_falls_back_with_a_warning(monkeypatch, tmp_path):
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "no-such-compiler-hierlin")
    with pytest.warns(RuntimeWarning, match="using the Python backend.*no C compiler"):
        ctrl = hl.GeometricController(QuadLoad(), hl.Saddle(7.0))
    assert ctrl.backend == "python"
    with pytest.raises(KernelBuildError, match="no C compiler"):
        hl.GeometricController(QuadLoad(), hl.Saddle(7.0), backend="compiled")


class _FreeFall(Reference):
    """z_d = -g t^2 / 2 on [0, 10] s: the load falls freely, the cable is slack, the flatness
    map is singular at every t. Its C form is the same polynomial."""

    def derivatives(self, t, order):
        t = np.asarray(t, dtype=float)
        D = np.zeros(t.shape + (order + 1, 4))
        D[..., 0, 2] = -9.81 * t ** 2 / 2
        if order >= 1:
            D[..., 1, 2] = -9.81 * t
        if order >= 2:
            D[..., 2, 2] = -9.81
        return D

    def c_form(self):
        zero = np.zeros((1, 3))
        return piecewise_polynomial_c_form([0.0, 10.0], [zero, zero, [[0.0, 0.0, -9.81 * 100 / 2]], zero])


@pytest.mark.parametrize("law", ["geometric", "hover-lqr-ff"])
@pytest.mark.parametrize("backend", ["compiled", "python"])
def test_a_singular_flatness_map_is_refused_on_both_backends(law, backend):
    cls, fixed = LAWS[law]
    ctrl = cls(QuadLoad(), _FreeFall(), backend=backend, **fixed)
    x = hl.paper_initial_state()
    with pytest.raises(SingularStateError, match="free fall"):
        ctrl(2.0, x)
    with pytest.raises(SingularStateError, match="free fall"):
        ctrl(np.array([1.0, 2.0]), np.stack([x, x]))


@pytest.mark.parametrize("backend", ["compiled", "python"])
def test_an_undefined_cable_command_raises_instead_of_nan(backend):
    """Closed form: at hover with k_x = m g / 2 and the load 2 m above the reference, at rest,
    A = -k_x e_x + m g e3 = 0, so the commanded cable direction -A / |A| is undefined."""
    model = QuadLoad()
    m_g = model.params.m_total * model.params.g
    ctrl = hl.GeometricController(model, hl.Hover(position=(0.0, 0.0, 0.0)), k_x=m_g / 2, backend=backend)
    x = hl.paper_initial_state()
    x[9] = 2.0
    for call in (ctrl, ctrl.control_unchecked):
        with pytest.raises(SingularStateError, match="geometric controller has no finite input"):
            call(0.0, x)
    x[9] = 1.5  # 0.5 m lower it is defined again
    assert np.all(np.isfinite(ctrl(0.0, x)))


BAD = [
    (lambda x: x[:5], "shape"),
    (lambda x: np.where(np.arange(19) == 8, np.nan, x), "NaN or Inf"),
    (lambda x: x * np.where(np.arange(19) < 4, 1.1, 1.0), "unit norm"),
    (lambda x: np.concatenate([x[:16], [1.0, 0.0, 0.3]]), r"\(p, omega\)"),
]


@pytest.mark.parametrize("law", list(LAWS))
def test_bad_inputs_get_the_python_errors(law):
    model = QuadLoad()
    c, p = _pair(law, model, hl.Saddle(7.0))
    x = reference_state(hl.Saddle(7.0), 0.5, model.params)
    keep = x.copy()
    for make, match in BAD:
        bad = make(x.copy())
        for ctrl in (c, p):
            with pytest.raises(InvalidInputError, match=match):
                ctrl(0.5, bad)
            with pytest.raises(InvalidInputError, match=match):
                ctrl(0.5, np.stack([x, bad]) if bad.shape == x.shape else bad[None])
    for ctrl in (c, p):
        for t, match in ((np.nan, "finite"), ("soon", "real number"), (np.zeros(2), "scalar")):
            with pytest.raises(InvalidInputError, match=match):
                ctrl(t, x)
        with pytest.raises(InvalidInputError, match=r"shape \(3,\)"):
            ctrl(np.zeros(2), np.stack([x, x, x]))
    np.testing.assert_array_equal(x, keep)  # nothing changed the caller's array
    with pytest.raises(InvalidInputError, match="backend must be 'auto', 'compiled' or 'python'"):
        LAWS[law][0](model, hl.Saddle(7.0), backend="gpu", **LAWS[law][1])


def test_non_contiguous_and_list_states_take_the_checked_path():
    model = QuadLoad()
    c, p = _pair("geometric", model, hl.Saddle(7.0))
    X = np.stack([reference_state(hl.Saddle(7.0), t, model.params, offset=(0.2, 0, 0)) for t in (0.1, 0.2)])
    wide = np.repeat(X, 2, axis=1)[:, ::2]  # a strided view
    assert not wide.flags.c_contiguous
    np.testing.assert_array_equal(c(0.3, wide), c(0.3, X))
    _assert_close(c(0.3, X[0].tolist()), p(0.3, X[0]))
    assert c(0.3, np.zeros((0, 19))).shape == (0, 4)


def test_generated_laws_and_their_sizes():
    for law in bk.LAWS:
        ex = bk.baseline_expressions(law)
        src, n_ops = bk.baseline_c_source(ex)
        assert f"static int hb_{law}(double t, const double *restrict x, const ctx_t *restrict s" in src
        assert 0 < n_ops and len(ex.args) == len(set(ex.args))
    with pytest.raises(InvalidInputError, match="law must be one of"):
        bk.baseline_expressions("pid")


def test_the_laws_can_be_included_together_in_another_extension(tmp_path):
    """The documented entry points: the three laws, each with its own prefix, in one translation
    unit after the ABI, the references and the chart (as the compiled flight loop will hold
    them), compile cleanly."""
    import subprocess
    import sysconfig
    from hierlin.codegen.abi import c_source
    from hierlin.codegen.build import compiler
    from hierlin.codegen.c_kernel import reference_c_source
    laws = "\n".join(bk.baseline_c_source(bk.baseline_expressions(law), f"flight_{law}")[0] for law in bk.LAWS)
    src = ("#define PY_SSIZE_T_CLEAN\n#include <Python.h>\n#include <math.h>\n#include <string.h>\n"
           "#define NX 19\n#define NU 4\n#define NP 13\n#define NXI 64\n" + c_source() + reference_c_source("hl")
           + bk.chart_c_source() + laws
           + "int flight_step(double t, const double *x, const ctx_t *s, double *u)\n"
             "{ return flight_geometric(t, x, s, u) || flight_hover_lqr(t, x, s, u) || flight_hover_lqr_ff(t, x, s, u); }\n")
    path = tmp_path / "flight.c"
    path.write_text(src)
    out = subprocess.run([compiler(), "-std=c99", "-Wall", "-Werror", "-Wno-unused-function", "-c",
                          f"-I{sysconfig.get_paths()['include']}", str(path), "-o", str(tmp_path / "flight.o")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
