"""The compiled sample-and-hold flight (hierlin.sim.flight) against its reference, the Python
loop (hierlin.sim.sampled.run_sampled), run after run with the same seeds: the same status,
message, stop time, number of periods and right-hand sides, the same instants, and the states
and applied inputs equal to rounding: the C performs the Python floats' operations in their
order, so the two differ by rounding only (SIMD, FMA, BLAS sums), bounded by
tolerances.loop_roundoff from each run's periods and right-hand sides (conftest.assert_same_run;
measured: 0 for the hierarchical law, ~1e-16 for SampledDataController, whose Simpson average
NumPy sums with BLAS). Short flights."""

import warnings

import numpy as np
import pytest

import hierlin as hl
from hierlin.control.baselines import GeometricController, SampledDataController
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.params import QuadLoadParams
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold
from hierlin.sim.batch import simulate_batch
from hierlin.sim.events import Watch
from hierlin.sim.flight import held_compiled_unavailable, plan_flight, run_held_compiled
from hierlin.sim.sampled import run_sampled
from hierlin.vehicles.system import SystemPlant
from conftest import assert_same_run
from tolerances import FEW_OPS, LAW_ROUNDOFF, roundoff

MODEL = hl.QuadLoad()
KW = dict(norm_tol=1e-6, singular_margin=1e-6)
NOISE = MeasurementNoise(position=1e-3, velocity=1e-3, attitude=1e-4, rate=1e-3, cable=1e-4, cable_rate=1e-3, seed=3)
MISMATCH = QuadLoadParams(m_L=0.12)  # the load 20 % heavier than the controller's model
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    ODD = QuadLoadParams(m_B=0.21, m_L=0.09, J_B=((2.1e-3, 1e-5, 0.0), (1e-5, 1.9e-3, 0.0), (0.0, 0.0, 4.1e-3)),
                         l=0.95, g=9.80)


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_flight_engine")


@pytest.fixture(scope="module")
def saddle():
    return hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="compiled")


def both(plant, ctrl, x0, t_end, sampling, **kw):
    kw = {**KW, **kw}
    a = run_sampled(plant, ctrl, np.array(x0, dtype=float), t_end, sampling, **kw)
    b = run_held_compiled(plant, ctrl, np.array(x0, dtype=float), t_end, sampling, **kw)
    assert_same_run(a, b)
    return a, b


CONDITIONS = {
    "none": SampleAndHold(100.0),
    "delay": SampleAndHold(100.0, delay=0.02),
    "limits": SampleAndHold(100.0, limits=ActuatorLimits(f_max=3.2, M_max=(0.002, 0.002, 0.01))),
    "noise": SampleAndHold(100.0, noise=NOISE),
    "constant force": SampleAndHold(100.0, disturbance=Disturbance(load=(0.1, 0, 0), drone=(0, 0.05, 0))),
    "gust": SampleAndHold(100.0, disturbance=Disturbance(gust_load=(0.1, 0, 0.05), gust_drone=(0, 0.1, 0),
                                                         gust_start=0.2, gust_duration=0.5)),
    "random force": SampleAndHold(100.0, disturbance=Disturbance(random_load=0.1, random_drone=0.05,
                                                                 random_hold=0.05, seed=7)),
    "cut last period": SampleAndHold(30.0, max_substep=0.004),
    "everything": SampleAndHold(100.0, delay=0.01, limits=ActuatorLimits(f_max=4.0, M_max=(0.01, 0.01, 0.01)),
                                noise=NOISE, disturbance=Disturbance(load=(0.05, 0, 0), gust_load=(0, 0.1, 0),
                                                                     gust_start=0.3, random_load=0.05, seed=2)),
}


@pytest.mark.parametrize("name", sorted(CONDITIONS))
def test_every_condition_flies_as_the_python_loop(saddle, name):
    t_end = 0.237 if name == "cut last period" else 1.0
    a, _ = both(MODEL, saddle, hl.paper_initial_state(), t_end, CONDITIONS[name])
    assert a[3] is hl.Status.COMPLETED and a[0][-1] == t_end


@pytest.mark.parametrize("params", [MISMATCH, ODD], ids=["heavier load", "every parameter"])
def test_model_mismatch_flies_the_plants_own_parameters(saddle, params):
    """The plant's parameters reach the C plant (a full J_B and another g included): the
    mismatched flight equals the Python one and differs from the nominal flight."""
    plant = hl.QuadLoad(params)
    a, b = both(plant, saddle, hl.paper_initial_state(), 1.0, CONDITIONS["everything"])
    nominal = run_held_compiled(MODEL, saddle, hl.paper_initial_state(), 1.0, CONDITIONS["everything"], **KW)
    assert np.abs(nominal[1][-1] - b[1][-1]).max() > 1e-4


@pytest.mark.parametrize("name", ["none", "everything"])
def test_sampled_data_controller_flies_as_the_python_loop(saddle, name):
    both(hl.QuadLoad(MISMATCH), SampledDataController(saddle, 100.0), hl.paper_initial_state(), 1.0,
         CONDITIONS[name])


REFERENCES = {
    "saddle": hl.Saddle(7.0),
    "hover": hl.Hover(position=(0.5, -0.3, 1.0), yaw=0.2),
    "circle": hl.Circle(period=8.0, radius=2.0, center=(0.3, -0.2), height=0.5, yaw=0.1),
    "figure8": hl.FigureEight(period=10.0, size=2.0, height=0.5, climb=0.3),
    "step": hl.Step(start=(0.0, 0.0, 0.0), end=(3.0, 0.0, 1.0), t0=0.5, duration=3.0),
    "waypoints": hl.Waypoints([[0, 0, 0], [1, 0.5, 0.5], [2, 0, 1], [3, -0.5, 0.5]], times=[0, 2, 4, 6]),
}


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_every_shipped_reference(name):
    ref = REFERENCES[name]
    ctrl = hl.HierarchicalController(MODEL, ref, backend="compiled")
    x0 = reference_state(ref, 0.0, MODEL.params, offset=(0.2, -0.1, 0.1))
    a, _ = both(hl.QuadLoad(MISMATCH), ctrl, x0, 1.0, SampleAndHold(100.0, noise=NOISE))
    assert a[3] is hl.Status.COMPLETED


def test_noise_draws_in_one_call_are_the_per_instant_draws():
    """What the compiled flight relies on: one normal(size=(n, 19)) gives the numbers of n
    calls of normal(size=19), and skipping k draws in one call continues the same stream."""
    one = np.random.default_rng(11).normal(size=(40, 19))
    rng = np.random.default_rng(11)
    np.testing.assert_array_equal(one, np.array([rng.normal(size=19) for _ in range(40)]))
    rng = np.random.default_rng(11)
    rng.normal(size=(25, 19))
    np.testing.assert_array_equal(rng.normal(size=19), one[25])


# ---------------------------------------------------------------- runs that end early
def test_singular_decoupling_mid_run(saddle):
    """T = 6 from eq. (18): R(3,3) or det beta2 ends the run between 2 and 3 s; the compiled
    flight hands the period to the Python loop, which ends it the same way."""
    ctrl = hl.HierarchicalController(MODEL, hl.Saddle(6.0), backend="compiled")
    a, _ = both(MODEL, ctrl, hl.paper_initial_state(), 3.0, SampleAndHold(100.0))
    assert a[3] is hl.Status.SINGULAR_DECOUPLING and 2.0 < a[5] < 3.0


def test_singular_start():
    ctrl = hl.HierarchicalController(MODEL, hl.Hover(position=(0, 0, -20.0)), backend="compiled")
    a, _ = both(MODEL, ctrl, hl.paper_initial_state(), 1.0, SampleAndHold(100.0))
    assert a[3] is hl.Status.SINGULAR_DECOUPLING and a[5] == 0.0 and "initial state is singular" in a[4]


def test_slack_cable_from_a_gust():
    ctrl = hl.HierarchicalController(MODEL, hl.Hover(), backend="compiled")
    s = SampleAndHold(100.0, disturbance=Disturbance(gust_load=(0, 0, 2.0), gust_start=0.3, gust_duration=0.5))
    a, _ = both(MODEL, ctrl, hl.hover_state([0, 0, 0]), 2.0, s)
    assert a[3] is hl.Status.SLACK_CABLE and 0.3 < a[5] < 0.8


def test_norm_drift(saddle):
    # tol: not a bound: norm_tol, a setting below the RK4 loop's drift, so that the run ends with NORM_DRIFT
    a, _ = both(MODEL, saddle, hl.paper_initial_state(), 1.0, SampleAndHold(100.0), norm_tol=1e-15)
    assert a[3] is hl.Status.NORM_DRIFT and 0 < a[5] < 1.0


def test_a_monitor_below_the_margin(saddle):
    """singular_margin = 0.5: a monitor that falls to half its initial magnitude ends the run
    (the margin test of the Watch, in C and in Python alike)."""
    a, _ = both(MODEL, saddle, hl.paper_initial_state(), 3.0, SampleAndHold(100.0), singular_margin=0.5)
    assert a[3] is not hl.Status.COMPLETED and "below singular_margin" in a[4]


def test_controller_refusal_mid_run(saddle):
    """A 0.5 Hz hold over 2 s RK4 steps (norm and margin checks off) drives the law to an input
    beyond its bound at t = 4 s: the kernel refuses the state, the Python loop names it."""
    a, _ = both(MODEL, saddle, hl.paper_initial_state(), 20.0, SampleAndHold(0.5, max_substep=2.0),
                norm_tol=1e300, singular_margin=0)
    assert a[3] is hl.Status.SINGULAR_DECOUPLING and a[5] == 4.0 and "exceeds" in a[4]


@pytest.fixture(scope="module")
def double_integrator():
    """A user's ControlAffineSystem: p'' = a, tracking x_d with one layer."""
    system = hl.ControlAffineSystem.from_fields("double integrator", ["p", "v"], ["a"],
                                                lambda s: ([s[1], 0], [[0, 1]]))
    lin = hl.linearize(system, [hl.Layer((system.states[0] - hl.signal("x_d"),), ("a",), name="position")])
    ref = hl.Hover(position=(1.0, 0.0, 0.0))
    return system, hl.LinearizingController(lin, ref, backend="compiled")


def test_a_users_system_flies_as_the_python_loop(double_integrator):
    system, ctrl = double_integrator
    a, _ = both(SystemPlant(system), ctrl, [0.0, 0.0], 3.0, SampleAndHold(20.0, delay=0.05))
    assert a[3] is hl.Status.COMPLETED and abs(a[1][-1, 0] - 1.0) < 0.5


def test_a_state_that_overflows_ends_as_in_the_python_loop(double_integrator):
    """Held over 10 s the loop x+ = -9 x (gain 1) overflows: the state becomes non-finite."""
    system, ctrl = double_integrator
    a, _ = both(SystemPlant(system), ctrl, [0.5, 0.0], 1e4, SampleAndHold(0.1, max_substep=10.0))
    assert a[3] is not hl.Status.COMPLETED and a[5] < 1e4
    assert np.all(np.isfinite(a[1]))


# ---------------------------------------------------------------- what cannot be flown
def test_unavailable_cases_say_why(saddle, double_integrator):
    s = SampleAndHold(100.0)
    assert held_compiled_unavailable(MODEL, saddle, s) is None
    assert held_compiled_unavailable(MODEL, SampledDataController(saddle, 100.0), s) is None
    geo = GeometricController(MODEL, hl.Saddle(7.0))
    assert "GeometricController has none" in held_compiled_unavailable(MODEL, geo, s)
    py = hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="python")
    assert "Python backend" in held_compiled_unavailable(MODEL, py, s)
    system, ctrl = double_integrator
    assert "is none of them" in held_compiled_unavailable(MODEL, ctrl, s)
    assert "is none of them" in held_compiled_unavailable(SystemPlant(system), saddle, s)
    noisy = SampleAndHold(20.0, noise=MeasurementNoise(position=0.1))
    assert "quad-load plant only" in held_compiled_unavailable(SystemPlant(system), ctrl, noisy)
    assert "SampleAndHold" in held_compiled_unavailable(MODEL, saddle, 100.0)
    with pytest.raises(hl.InvalidInputError, match="GeometricController has none"):
        run_held_compiled(MODEL, geo, hl.paper_initial_state(), 1.0, s, **KW)
    with pytest.raises(hl.InvalidInputError, match="at most 64 RK4 substeps"):
        run_held_compiled(MODEL, SampledDataController(saddle, 100.0, substeps=66), hl.paper_initial_state(),
                          1.0, s, **KW)


def test_inputs_are_not_changed(saddle):
    x0 = hl.paper_initial_state()
    keep = x0.copy()
    run_held_compiled(MODEL, saddle, x0, 0.1, CONDITIONS["everything"], **KW)
    np.testing.assert_array_equal(x0, keep)


# ---------------------------------------------------------------- batches
@pytest.fixture(scope="module")
def saddle6():
    return hl.HierarchicalController(MODEL, hl.Saddle(6.0), backend="compiled")


def _mixed_batch(n=10, mixed_rates=True):
    """n flights with their own vehicles, conditions and seeds; from eq. (18) at T = 6 most of
    them end early, at different times and with different statuses (mixed rates: 100 and 50 Hz;
    a SampledDataController flies at its own rate only)."""
    rng = np.random.default_rng(0)
    params = [QuadLoadParams(m_L=0.1 * (1 + 0.2 * rng.uniform(-1, 1))) for _ in range(n)]
    conds = [SampleAndHold(100.0 if i % 3 or not mixed_rates else 50.0, delay=0.01 * (i % 2),
                           limits=ActuatorLimits(f_max=8.0) if i % 4 == 0 else None,
                           noise=MeasurementNoise(position=1e-3, attitude=1e-4 * (i % 5), seed=i),
                           disturbance=Disturbance(load=(0.05 * i, 0, 0), gust_load=(0, 0, 0.5 * (i % 3)),
                                                   gust_start=0.5, random_load=0.02, seed=100 + i))
             for i in range(n)]
    return params, conds, np.tile(hl.paper_initial_state(), (n, 1))


@pytest.mark.parametrize("sampled", [False, True], ids=["hierarchical", "sampled-data"])
def test_batch_flights_are_the_single_flights_bit_for_bit(saddle6, sampled):
    ctrl = SampledDataController(saddle6, 100.0) if sampled else saddle6
    params, conds, x0 = _mixed_batch(mixed_rates=not sampled)
    res = simulate_batch(ctrl, x0, 3.0, conds, params=params, trajectories=True, chunk=4, nthreads=2)
    assert len(res) == 10 and len(set(res.t_stop)) > 5  # they end at different times
    assert len(set(res.status)) >= 2 and not all(res.completed)
    for i in range(10):
        T, X, U, status, message, t_stop, n_steps, _, _ = run_held_compiled(
            hl.QuadLoad(params[i]), ctrl, x0[i], 3.0, conds[i], **KW)
        Tb, Xb, Ub = res.trajectories[i]
        assert res.status[i] is status and res.message[i] == message and res.t_stop[i] == t_stop
        assert res.n_steps[i] == n_steps
        np.testing.assert_array_equal(Tb, T)
        np.testing.assert_array_equal(Xb, X)
        np.testing.assert_array_equal(Ub, U)
        np.testing.assert_array_equal(res.x_final[i], X[-1])
        # the metrics from their definitions, on the single flight
        e = np.linalg.norm(X[:, 7:10] - ctrl.reference(T)[:, :3], axis=1)
        # the same X (bit for bit, above); the C's norm and the reference's jets vs NumPy's: FEW_OPS of the
        # error's scale, and for the rms its 3 operations per sample summed: roundoff(3 n)
        assert abs(res.max_error[i] - e.max()) <= FEW_OPS * e.max()
        assert abs(res.rms_error[i] - np.sqrt(np.mean(e ** 2))) <= (FEW_OPS + roundoff(3 * len(e))) * e.max()
        assert res.peak_thrust[i] == U[:, 0].max()
        F = [conds[i].disturbance.forces(float(t)) for t in T]
        tension = hl.QuadLoad(params[i]).monitor_values(T, X, U[np.maximum(np.arange(len(T)) - 1, 0)],
                                                        forces=(np.array([a for a, _ in F]), np.array([b for _, b in F])))
        # the tension's ~50 operations (R e3, p', the forces), condition 10 (m_B l |p'|^2 - f (p, R e3) cancels)
        tension_tol = roundoff(50, condition=10, scale=max(1.0, np.abs(tension).max()))
        assert abs(res.min_tension[i] - tension.min()) <= tension_tol


def test_batch_shared_conditions_and_seeds(saddle):
    """One SampleAndHold for all; per-flight seeds replace its noise and force seeds; the
    results are read-only."""
    s = CONDITIONS["everything"]
    res = simulate_batch(saddle, hl.paper_initial_state(), 0.5, s, noise_seeds=[1, 2, 1],
                         disturbance_seeds=[5, 6, 5])
    assert all(res.completed)
    np.testing.assert_array_equal(res.x_final[0], res.x_final[2])
    assert np.abs(res.x_final[0] - res.x_final[1]).max() > 0
    import dataclasses
    one = run_held_compiled(MODEL, saddle, hl.paper_initial_state(), 0.5,
                            dataclasses.replace(s, noise=dataclasses.replace(s.noise, seed=2),
                                                disturbance=dataclasses.replace(s.disturbance, seed=6)), **KW)
    np.testing.assert_array_equal(res.x_final[1], one[1][-1])
    with pytest.raises(ValueError):
        res.t_stop[0] = 1.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(t_end=-1.0), "t_end"),
    (dict(x0=np.zeros((2, 5))), "x0"),
    (dict(x0=np.zeros((2, 19))), r"x0\[0\]"),
    (dict(params=[QuadLoadParams()] * 3), "disagree on the number of flights"),
    (dict(params=["heavy", "light"]), r"params\[0\] must be a QuadLoadParams"),
    (dict(sampling=[SampleAndHold(100.0), 5.0]), r"sampling\[1\]"),
    (dict(noise_seeds=[1, -2]), "noise_seeds"),
    (dict(disturbance_seeds=[1, 2]), "disturbance_seeds.*no disturbance"),
    (dict(chunk=0), "chunk"),
    (dict(nthreads=1.5), "nthreads"),
    (dict(singular_margin=2.0), "singular_margin"),
    (dict(x0=np.zeros((0, 19))), "at least one flight"),
    (dict(trajectories="yes"), "trajectories must be True or False"),
])
def test_batch_bad_inputs(saddle, kwargs, match):
    args = dict(x0=np.tile(hl.paper_initial_state(), (2, 1)), t_end=0.1,
                sampling=SampleAndHold(100.0, noise=MeasurementNoise(position=1e-3)))
    args.update(kwargs)
    with pytest.raises(hl.InvalidInputError, match=match):
        simulate_batch(saddle, args.pop("x0"), args.pop("t_end"), args.pop("sampling"), **args)


def test_a_law_without_a_compiled_flight_flies_its_batch_in_the_python_loop():
    """The geometric law and the paper's law on the Python backend have no compiled flight:
    their batches fly in the sample-and-hold loop, each flight the single flight of simulate."""
    x0 = hl.paper_initial_state()
    for law in (GeometricController(MODEL, hl.Saddle(7.0)),
                hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="python")):
        batch = simulate_batch(law, np.stack([x0, x0]), 0.1, SampleAndHold(100.0), trajectories=True)
        one = hl.simulate(MODEL, law, x0, 0.1, sampling=SampleAndHold(100.0))
        assert batch.settings["engine"] == "python" and batch.status == (one.status,) * 2
        np.testing.assert_array_equal(batch.trajectories[1][1], one.x)
    assert simulate_batch(law, x0, 0.05, SampleAndHold(100.0)).settings["nthreads"] == 1


@pytest.mark.parametrize("sampled", [False, True], ids=["hierarchical", "sampled-data"])
def test_the_monitors_computed_in_c_are_the_watchs(saddle, sampled):
    """The C loop computes the Watch's monitors at every instant (the determinants, R(3,3),
    N1, f / (m g), the yaw coordinate, the tension with the forces); the Python Watch, one state
    at a time as the Python loop asks it, is the reference: equal to LAW_ROUNDOFF relative (the
    monitors are the law's products and quotients, the C's and NumPy's rounding)."""
    ctrl = SampledDataController(saddle, 100.0) if sampled else saddle
    plant = hl.QuadLoad(ODD)
    s = CONDITIONS["everything"]
    plan = plan_flight(plant, ctrl, hl.paper_initial_state(), 1.0, s, singular_margin=1e-6)
    n = plan.n_int
    T, X, U, FR = np.empty(n + 1), np.empty((n + 1, 19)), np.empty((n, 4)), np.zeros((n + 1, 6))
    G = np.empty((n + 1, plan.n_monitors))
    code, _, n_saved, _ = plan.module.fly(plan.x0, plan.fc, plan.ctx, plan.noise, plan.table, T, X, U, FR, G)
    assert code == 0 and n_saved == n + 1
    watch = Watch(plant, ctrl, plant_monitor=lambda t, x, u: plant.monitor_values(t, x, u, forces=s.disturbance.forces(t)))
    assert G.shape[1] == len(watch.specs) == (1 if sampled else 7)
    for k in range(n + 1):
        d = ctrl.evaluate_fast(T[k], X[k]) if watch.controller_specs else None
        want = watch.values(T[k], X[k], U[max(k - 1, 0)], d)
        np.testing.assert_allclose(G[k], want, rtol=LAW_ROUNDOFF, atol=0)  # each monitor to its own scale
