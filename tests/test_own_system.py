"""A user's own system through the public API: the planar quadrotor with a thrust extension of
``examples/own_system.py`` (walk-through: ``docs/own-system.md``).

Oracles: the decoupling matrix, its determinant and the drift terms derived by hand (compared
symbolically, with m, J, g as symbols); the closed loop's linear response
exp((A + BF) t) xi(0) (``res.max_deviation``); the SciPy loop for the compiled loop; the
controller itself for the exported C.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import symengine as se
import sympy

import hierlin as hl
from hierlin.codegen.c_kernel import export_c99
from hierlin.constraints import UnitNorm
from hierlin.control.protocols import Controller, Plant, satisfies
from hierlin.engine.symbolic import is_structurally_zero
from hierlin.vehicles.system import SystemPlant
from tolerances import FEW_OPS, LAW_ROUNDOFF, law_roundoff, run_ode_bound, two_runs_ode_bound

ROOT = Path(__file__).resolve().parents[1]

# The SciPy and compiled loops' |h - L| and the drift of a declared norm are bounded by the run's
# own integration error, tolerances.run_ode_bound: DOP853 with rtol 1e-10, atol 1e-12 keeps each
# accepted step's local error below 1e-10 |x| + 1e-12, and the closed loop, linear and
# exponentially stable in xi, does not amplify them: at most their sum, 106 steps x 6e-10 for
# states up to |f| = 6 N = 6.4e-8 m (measured: 1.4e-9 m). Any modelling error shows as 1e-3 and
# more. Two such runs that differ by rounding only (the C kernel against the generated Python,
# the compiled loop against SciPy's) are bounded by the sum of their integration bounds, not by
# the rounding alone: a rounding-level change moves the error-controlled steps, and with them
# the local errors (x0 changed by one ulp moves this run by 2.8e-10): tolerances.two_runs_ode_bound.


def _load_example():
    spec = importlib.util.spec_from_file_location("own_system", ROOT / "examples" / "own_system.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["own_system"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


ex = _load_example()


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_own_system")


@pytest.fixture(scope="module")
def system():
    return ex.planar_system()


@pytest.fixture(scope="module")
def lin(system):
    return hl.linearize(system, [ex.position_layer(system)])


@pytest.fixture(scope="module")
def ctrls(lin):
    return {backend: ex.controller(lin, backend) for backend in ("python", "compiled")}


@pytest.fixture(scope="module")
def scipy_runs(system, ctrls):
    return {b: hl.simulate(system, c, np.array(ex.X0), ex.T_END, integrator="python") for b, c in ctrls.items()}


def _x_singular():
    x = np.array(ex.X0)
    x[6] = 0.0  # f = 0: det beta = f / (m^2 J) = 0
    return x


# ---------------------------------------------------------------- the engine's structural facts
def test_relative_degrees_and_full_dimension(system, lin):
    assert lin.relative_degrees == ((4, 4),)
    assert lin.dimension == len(system.states) == 8  # no zero dynamics
    assert set(lin.signal_orders) == {"x_d", "z_d"} and lin.signal_orders["x_d"] == 4


def test_decoupling_matrix_matches_hand_derivation():
    """beta, det beta, b and the chains of the engine equal the hand derivation exactly, with
    m, J, g as symbols (so for every parameter value)."""
    m, J, g = se.symbols("m J g")
    sysm = hl.ControlAffineSystem.from_fields("planar, symbolic parameters", ex.STATE_NAMES,
                                              ex.INPUT_NAMES, lambda s: ex.planar_fields(s, m, J, g))
    lin = hl.linearize(sysm, [ex.position_layer(sysm)])
    x, z, th, vx, vz, om, f, fd = sysm.states
    s, c = se.sin(th), se.cos(th)
    xd = [hl.signal("x_d", k) for k in range(5)]
    zd = [hl.signal("z_d", k) for k in range(5)]
    layer = lin.layers[0]
    beta = [[-s / m, -f * c / (m * J)],
            [c / m, -f * s / (m * J)]]
    b = [-(2 * fd * c * om - f * s * om ** 2) / m - xd[4],
         -(2 * fd * s * om + f * c * om ** 2) / m - zd[4]]
    chains = [(x - xd[0], vx - xd[1], -f * s / m - xd[2], -(fd * s + f * c * om) / m - xd[3]),
              (z - zd[0], vz - zd[1], f * c / m - g - zd[2], (fd * c - f * s * om) / m - zd[3])]
    for i in range(2):
        for j in range(2):
            assert is_structurally_zero(layer.beta[i][j] - beta[i][j]), (i, j)
        assert is_structurally_zero(layer.b[i] - b[i]), i
        for k in range(4):
            assert is_structurally_zero(layer.xi[i][k] - chains[i][k]), (i, k)
    det = se.DenseMatrix(layer.beta).det()
    assert sympy.simplify(sympy.sympify(str(det)) - sympy.sympify("f/(m**2*J)")) == 0


def test_decoupling_matrix_of_the_numeric_system(ctrls):
    """The numeric system (m = 0.5 kg, J = 0.01 kg m^2) at random states: det beta = f / (m^2 J)."""
    p = ex.PlanarParams()
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = rng.normal(size=8) * 2
        d = ctrls["python"].diagnostics(0.7, x)
        th, f = x[2], x[6]
        hand = np.array([[-np.sin(th) / p.m, -f * np.cos(th) / (p.m * p.J)],
                         [np.cos(th) / p.m, -f * np.sin(th) / (p.m * p.J)]])
        # tol: sin or cos (<= 4 ulp in any libm or SIMD path), a product and a quotient: <= 7 eps = 1.6e-15
        # relative each way, no cancellation; 1e-14 kept, looser
        np.testing.assert_allclose(d.betas[0], hand, rtol=1e-14, atol=0)
        # det = (s / m)(f s / (m J)) + (f c / (m J))(c / m) = f (s^2 + c^2) / (m^2 J): two positive terms,
        # ~12 roundings and the ulps of sin and cos: FEW_OPS relative
        assert d.dets[0] == pytest.approx(f / (p.m ** 2 * p.J), rel=FEW_OPS)


def test_without_the_extension_the_engine_refuses():
    """With the thrust itself as input the (x, z) decoupling matrix [[-s/m, 0], [c/m, 0]] is
    identically singular: the reason for the dynamic extension."""
    p = ex.PlanarParams()

    def fields(s):
        x, z, th, vx, vz, om = s
        return [vx, vz, om, 0, -p.g, 0], [[0, 0, 0, -se.sin(th) / p.m, se.cos(th) / p.m, 0],
                                          [0, 0, 0, 0, 0, 1 / p.J]]

    bare = hl.ControlAffineSystem.from_fields("planar, no extension", ex.STATE_NAMES[:6], ("f", "M"), fields)
    with pytest.raises(hl.LinearizationError, match="identically singular"):
        hl.linearize(bare, [hl.Layer((bare.states[0] - hl.signal("x_d"), bare.states[1] - hl.signal("z_d")),
                                     ("f", "M"))])


def test_contracts(system, ctrls):
    assert satisfies(SystemPlant(system), Plant) == []
    for c in ctrls.values():
        assert satisfies(c, Controller) == []


# ---------------------------------------------------------------- 1. the SciPy loop
@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_scipy_loop_is_the_linear_closed_loop(scipy_runs, backend):
    res = scipy_runs[backend]
    assert res.status is hl.Status.COMPLETED and res.t_final == ex.T_END
    assert np.max(np.abs(res.h)) > 0.2  # the outputs do move: the comparison is not 0 = 0
    assert np.all(res.max_deviation <= run_ode_bound(res)), res.max_deviation
    # tol: not a bound: the defaults of Solver() (DOP853, rtol 1e-10, atol 1e-12), as the run records them
    assert res.settings["rtol"] == 1e-10 and res.settings["atol"] == 1e-12


def test_backends_agree(scipy_runs):
    # the same loop with the law in C and in Python (measured: 3.5e-10, where x0 moved by one ulp gives 2.8e-10)
    a, b = scipy_runs["compiled"], scipy_runs["python"]
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=two_runs_ode_bound(a, b))


# ---------------------------------------------------------------- 2. the compiled loop
def test_compiled_loop(system, ctrls, scipy_runs):
    res = hl.simulate(system, ctrls["compiled"], np.array(ex.X0), ex.T_END, integrator="compiled")
    assert res.status is hl.Status.COMPLETED and res.t_final == ex.T_END
    assert np.all(res.max_deviation <= run_ode_bound(res)), res.max_deviation
    # same method, tolerances and step control as SciPy's DOP853 (measured gap: 1.4e-12)
    np.testing.assert_allclose(res.x_final, scipy_runs["compiled"].x_final, rtol=0,
                               atol=two_runs_ode_bound(res, scipy_runs["compiled"]))


# ---------------------------------------------------------------- 3. sample-and-hold
def test_sample_and_hold(system, ctrls, scipy_runs):
    x0 = np.array(ex.X0)
    runs = {rate: hl.fly(system, ctrls["compiled"], x0, ex.T_END, control_rate=rate)
            for rate in (100, 200)}
    held = runs[200]
    assert held.status is hl.Status.COMPLETED and held.t_final <= ex.T_END
    # Holding u over Ts = 5 ms perturbs the linear closed loop by O(Ts): measured max |h - L|
    # 1.9e-3 m at 200 Hz, twice that at 100 Hz (first order); bound: 2.5x the measurement.
    dev = {rate: float(r.max_deviation.max()) for rate, r in runs.items()}
    assert dev[200] <= 5e-3
    assert 1.6 <= dev[100] / dev[200] <= 2.4, dev
    # The target hover is an equilibrium of the held loop too (u = 0 there), so the error at
    # t_end is the decaying initial transient, as in continuous time (3.3e-5 m, slowest pole
    # real part -1.15 /s): measured 3.0e-5 m.
    err = ex.final_error(held)
    assert err <= 1e-4
    assert err <= 2 * ex.final_error(scipy_runs["compiled"])


def test_sample_and_hold_never_passes_t_end(system, ctrls):
    t_end = 1.2345  # not a multiple of the 5 ms period
    res = hl.fly(system, ctrls["compiled"], np.array(ex.X0), t_end, control_rate=200)
    assert res.status is hl.Status.COMPLETED
    # tol: the last instant is min(n dt, t_end), n = ceil(t_end / dt (1 - 1e-12)) (sim.sampled.run_held): t_end
    # itself here (246.9 periods), short of it by at most 1e-12 t_end where t_end / dt is within 1e-12 of an integer
    assert res.t_final <= t_end and res.t[-1] == pytest.approx(t_end, abs=1e-12 * t_end)


# ---------------------------------------------------------------- 4. no constraint is invented
def test_no_constraints_any_state_is_accepted(system, ctrls):
    plant = SystemPlant(system)
    assert plant.constraints() == () and system.constraints == ()
    wild = np.array([1.0, 2.0, 2.0, 30.0, -40.0, 50.0, 3.0, -7.0])  # theta = 2 rad, large rates
    np.testing.assert_array_equal(plant.validate_state(wild), wild)
    np.testing.assert_array_equal(plant.project(wild), wild)
    # tol: not a bound: norm_tol, a setting, the tightest there is: with nothing declared, NORM_DRIFT cannot happen
    res = hl.fly(system, ctrls["compiled"], wild, ex.T_END, norm_tol=1e-300)
    assert res.status is hl.Status.COMPLETED, res.message
    # larger states than X0 (|omega| up to 196 rad/s, 276 steps): run_ode_bound 5.4e-6; measured 5.4e-10
    assert np.all(res.max_deviation <= run_ode_bound(res))


def _unit_pitch_system():
    """The same quadrotor with the pitch as the unit vector (c, s) = (cos theta, sin theta):
    9 states, one constraint, ‖(c, s)‖ = 1 (the one direction the outputs do not see)."""
    p = ex.PlanarParams()

    def fields(st):
        x, z, c, s, vx, vz, om, f, fd = st
        drift = [vx, vz, -om * s, om * c, -f * s / p.m, f * c / p.m - p.g, 0, fd, 0]
        return drift, [[0] * 8 + [1], [0] * 6 + [1 / p.J, 0, 0]]

    names = ("x", "z", "c", "s", "vx", "vz", "omega", "f", "fdot")
    return hl.ControlAffineSystem.from_fields("planar, unit pitch vector", names, ex.INPUT_NAMES, fields,
                                              constraints=[UnitNorm(2, 2, "pitch")])


@pytest.fixture(scope="module")
def unit_pitch():
    system = _unit_pitch_system()
    lin = hl.linearize(system, [ex.position_layer(system)])
    th = 0.1
    x0 = np.array([0.3, -0.2, np.cos(th), np.sin(th), 0.5, -0.3, 0.2, 6.0, 1.0])
    return system, lin, ex.controller(lin, "python"), x0


def test_declared_constraint_is_checked(unit_pitch):
    system, lin, ctrl, x0 = unit_pitch
    assert SystemPlant(system).constraints() == (UnitNorm(2, 2, "pitch"),)
    assert lin.dimension == 8 and len(system.states) == 9  # the norm is the zero dynamics
    off = x0.copy()
    off[2] *= 1.001
    with pytest.raises(hl.InvalidInputError, match="pitch"):
        hl.simulate(system, ctrl, off, 1.0)
    # a projection and a norm: FEW_OPS
    np.testing.assert_allclose(np.linalg.norm(SystemPlant(system).project(off)[2:4]), 1.0, rtol=0, atol=FEW_OPS)
    res = hl.simulate(system, ctrl, x0, 3.0)
    assert res.status is hl.Status.COMPLETED, res.message
    assert np.all(res.max_deviation <= run_ode_bound(res))
    # |(c, s)| drifts by the integration error of c and s (and their hypot's rounding): run_ode_bound 3.6e-8
    # (59 steps, |x| <= 6); measured 8.7e-12
    assert np.max(np.abs(np.hypot(res.x[:, 2], res.x[:, 3]) - 1)) < run_ode_bound(res) + FEW_OPS
    # the check is live: a tolerance below the solver's drift ends the run with NORM_DRIFT
    # tol: not a bound: norm_tol, a setting below the solver's drift
    tight = hl.fly(system, ctrl, x0, 3.0, norm_tol=1e-15)
    assert tight.status is hl.Status.NORM_DRIFT and "pitch" in tight.message
    assert 0 < tight.t_final < 3.0


def test_controller_refuses_state_off_declared_manifold(unit_pitch):
    system, lin, ctrl, x0 = unit_pitch
    off = x0.copy()
    off[2] *= 1.001
    with pytest.raises(hl.InvalidInputError):
        ctrl(0.0, off)


# ---------------------------------------------------------------- 5. a singular start
LOOPS = {"scipy/python": ("python", {}), "scipy/compiled": ("compiled", {}),
         "compiled loop": ("compiled", {"integrator": "compiled"}),
         "sample-and-hold": ("compiled", {"control_rate": 200})}


@pytest.mark.parametrize("loop", list(LOOPS))
def test_singular_start_stops_at_t0(system, ctrls, loop):
    backend, options = LOOPS[loop]
    x_s = _x_singular()
    res = hl.fly(system, ctrls[backend], x_s, ex.T_END, **options)  # no exception
    assert res.status is not hl.Status.COMPLETED
    assert res.status in (hl.Status.SINGULAR_BETA1, hl.Status.SINGULAR_DECOUPLING,
                          hl.Status.NONFINITE_CONTROL), res.status
    assert res.t_final == 0.0 and len(res.t) == 1
    np.testing.assert_array_equal(res.x_final, x_s)
    assert np.all(np.isfinite(res.x)) and not np.any(np.isnan(res.u))
    assert res.dets[0, 0] == 0.0




@pytest.mark.parametrize("loop", list(LOOPS))
def test_singular_start_status_names_the_singularity(system, ctrls, loop):
    backend, options = LOOPS[loop]
    res = hl.fly(system, ctrls[backend], _x_singular(), ex.T_END, **options)
    assert res.status in (hl.Status.SINGULAR_BETA1, hl.Status.SINGULAR_DECOUPLING), res.message
    assert "det_beta1" in res.message


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_singular_state_raises_in_the_controller(ctrls, backend):
    with pytest.raises(hl.SingularStateError, match="det_beta1") as info:
        ctrls[backend](0.0, _x_singular())
    assert info.value.which == "det_beta1"


# ---------------------------------------------------------------- 6. the C99 export
@pytest.fixture(scope="module")
def exported(ctrls, tmp_path_factory):
    folder = tmp_path_factory.mktemp("planar_c")
    c, h = export_c99(ctrls["compiled"], folder, name="planar")
    return folder, c, h


def test_c99_matches_the_controller(ctrls, scipy_runs, exported):
    folder, _, h = exported
    assert "int planar_control(double t, const double x[8], double u[2], double diag[1]);" in h.read_text()
    ctrl = ctrls["python"]
    res = scipy_runs["compiled"]
    for k in (0, 170, 600):  # the start, mid-move (t = 1.7 s), hovering at the end point
        t, x = float(res.t[k]), res.x[k]
        rc, u_c, diag = ex.run_exported_c(folder, t, x)
        assert rc == 0
        u = ctrl(t, x)
        # the law two ways (the exported C, the generated Python): LAW_ROUNDOFF of max(1, |u|); det beta, a
        # product of the state's terms, to its own size
        np.testing.assert_allclose(u_c, u, rtol=LAW_ROUNDOFF, atol=law_roundoff(u))
        assert diag[0] == pytest.approx(ctrl.diagnostics(t, x).dets[0], rel=LAW_ROUNDOFF)
    rc, _, diag = ex.run_exported_c(folder, 0.0, _x_singular())
    assert rc == 1 and diag[0] == 0.0  # singular: refused, with det beta = 0


def test_c99_compiles_with_strict_warnings(exported):
    folder, c, _ = exported
    cc = shutil.which("gcc") or shutil.which("cc")
    out = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-c", str(c), "-o",
                          str(folder / "strict.o")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_c99_header_describes_this_system(exported):
    text = exported[2].read_text()
    assert "x[19]" not in text and "cable" not in text and "det(beta2)" not in text


# ---------------------------------------------------------------- the example and its doc
def test_example_runs(tmp_path, capsys, scipy_runs):
    numbers = ex.main(["--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "dimension 8 of 8 states" in out
    # the example flies the fixtures' runs (the same system, x0, t_end and settings): their integration
    # bounds; the compiled loop's gap to the SciPy loop as in test_compiled_loop (the same 106 steps)
    scipy = scipy_runs["compiled"]
    assert numbers["scipy_python"][0] <= run_ode_bound(scipy_runs["python"])
    assert numbers["compiled_loop"][1] <= run_ode_bound(scipy, factor=2)
    assert numbers["singular sample-and-hold"] == ("SINGULAR_DECOUPLING", 0.0)
    # the law two ways, relative to max|u| = 12 (>= 1: LAW_ROUNDOFF's max(1, |u|))
    assert numbers["c99"][0] == 0 and numbers["c99"][1] <= LAW_ROUNDOFF
    assert (tmp_path / "planar.c").exists() and (tmp_path / "planar.h").exists()


def test_doc_snippets_are_the_example():
    """Every Python block of docs/own-system.md is a verbatim piece of the example."""
    def lines(text):  # indentation aside: a snippet of main() is shown dedented
        return "\n".join(ln.strip() for ln in text.splitlines() if ln.strip())

    doc = (ROOT / "docs" / "own-system.md").read_text()
    src = lines((ROOT / "examples" / "own_system.py").read_text())
    blocks = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    assert len(blocks) >= 5
    for block in blocks:
        for piece in block.split("\n# ...\n"):
            assert lines(piece) in src, piece[:200]
