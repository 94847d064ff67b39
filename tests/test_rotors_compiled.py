"""Rotors and motors, drag and wind in the compiled sample-and-hold flight (hierlin.sim.flight,
codegen/plant.c) against its reference, the Python loop (hierlin.sim.sampled.run_sampled),
with the same seeds: the same status, message, stop time, periods, right-hand sides and
instants, the states and applied inputs equal to 1e-9 of their scale.

Why 1e-9 and not 0: the C performs the Python loop's floating-point operations in their order
(the saturation's closed form, the interpolation of the Dryden series, the drag), except the
small matrix products that NumPy leaves to BLAS (A t, A^-1 u, the wind axes times the
turbulence; BLAS may fuse and reorder), which differ in the last bit; the closed loop carries
such a difference along without growing it much (measured: 2.6e-12 over the 21 s T = 7
saddle with rotors, benchmarks/rotors.py; 5e-13 to its stop at 6.19 s with rotor limits at
1.2 x hover; 4e-15 with wind), so 1e-9 is a margin of over 100 over the largest measured
difference that still catches any different operation (a wrong branch of the
saturation moves a thrust by 1e-3 N or more)."""

import zlib

import numpy as np
import pytest

import hierlin as hl
from hierlin.control.baselines import GeometricController, SampledDataController
from hierlin.quadload.flatness import reference_state
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold
from hierlin.sim.events import Watch
from hierlin.sim.flight import held_compiled_unavailable, plan_flight, run_held_compiled
from hierlin.quadload.state import normalize_state
from hierlin.sim.measured import measured_controller
from hierlin.sim.plant_hold import compiled_hold
from hierlin.sim.sampled import hold_interval, held_rhs, run_sampled, total_forces
from hierlin.vehicles.rotors import rotor_thrusts, saturate
# two runs that perform the same operations (the C flight the Python hold's, in their order): conftest's bound
from conftest import assert_same_run
from tolerances import LAW_ROUNDOFF, PLANT_OPERATIONS, roundoff, run_roundoff

MODEL = hl.QuadLoad()
KW = dict(norm_tol=1e-6, singular_margin=1e-6)
NOISE = MeasurementNoise(position=1e-3, velocity=1e-3, attitude=1e-4, rate=1e-3, cable=1e-4, cable_rate=1e-3, seed=3)
WIND = hl.Wind(mean=(1.0, 0.5, 0.0), gust=(0.5, -0.3, 0.2), gust_start=0.3, gust_duration=0.5,
               turbulence=hl.Dryden(severity="moderate", seed=3, duration=2.0))
AERO = hl.Aerodynamics(wind=WIND)


@pytest.fixture(scope="module")
def saddle():
    return hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="compiled")


@pytest.fixture(scope="module")
def double_integrator():
    """A user's ControlAffineSystem: p'' = a, tracking x_d with one layer."""
    system = hl.ControlAffineSystem.from_fields("double integrator", ["p", "v"], ["a"],
                                                lambda s: ([s[1], 0], [[0, 1]]))
    lin = hl.linearize(system, [hl.Layer((system.states[0] - hl.signal("x_d"),), ("a",), name="position")])
    return system, hl.LinearizingController(lin, hl.Hover(position=(1.0, 0.0, 0.0)), backend="compiled")


def both(plant, ctrl, x0, t_end, sampling):
    ctrl = measured_controller(plant, ctrl)  # as simulate hands it to either loop
    a = run_sampled(plant, ctrl, np.array(x0, dtype=float), t_end, sampling, python_hold=True, **KW)
    b = run_held_compiled(plant, ctrl, np.array(x0, dtype=float), t_end, sampling, **KW)
    assert_same_run(a, b)
    return a, b


def _start(plant, ref=hl.Saddle(7.0)):
    return plant.extend_state(reference_state(ref, 0.0))


# ---------------------------------------------------------------- rotors
def test_rotors_without_saturation_fly_as_the_python_loop(saddle):
    plant = hl.RotorQuadLoad(limits=None)
    a, _ = both(plant, saddle, _start(plant), 2.0, SampleAndHold(100.0))
    assert a[3] is hl.Status.COMPLETED and a[1].shape == (201, 23)


def test_a_saturating_flight_takes_every_branch_as_the_python_loop(saddle):
    """Rotor limits 1.2 x hover on the T = 7 saddle: the commands leave the limits from the
    first second on (the thrust clipped, roll/pitch scaled, the yaw moved), the hierarchical
    law loses its decoupling at 6.19 s; both loops fly and stop alike."""
    limits = hl.RotorLimits.from_hover(ratio=1.2)
    plant = hl.RotorQuadLoad(limits=limits)
    a, b = both(plant, saddle, _start(plant), 21.0, SampleAndHold(100.0))
    T, X, U, status, message, t_stop = a[:6]
    assert status is hl.Status.SINGULAR_DECOUPLING and t_stop == pytest.approx(6.19)
    branches = {"inside": 0, "thrust": 0, "roll/pitch": 0, "yaw": 0}
    for u in U:
        t = rotor_thrusts(u, plant.layout)
        if np.all(t >= limits.t_min) and np.all(t <= limits.t_max):
            branches["inside"] += 1
            continue
        out = saturate(u, plant.layout, limits)
        branches["thrust"] += out[0] != u[0]
        branches["roll/pitch"] += bool(np.any(out[1:3] != u[1:3]))
        branches["yaw"] += out[3] != u[3]
    assert min(branches.values()) > 50, branches
    # tol: not rounding: a first-order motor (tau = 0.02 s) commanded at the limit is within e^(-s / tau) of t_max
    # after s seconds there, 1e-9 = e^(-20.7) after 0.41 s (the saturated stretches last longer: measured
    # 1.1e-15, RK4's rounding at the fixed point, a few eps t_max)
    assert X[:, 19:23].max() == pytest.approx(limits.t_max, abs=1e-9)  # the motors reach the limit


def test_rotor_limits_1_5_hover_complete_the_saddle(saddle):
    plant = hl.RotorQuadLoad()
    a, _ = both(plant, saddle, _start(plant), 3.0, SampleAndHold(100.0, delay=0.01))
    assert a[3] is hl.Status.COMPLETED


@pytest.mark.parametrize("sampled", [False, True], ids=["hierarchical", "sampled-data"])
def test_rotors_under_every_condition(saddle, sampled):
    ctrl = SampledDataController(saddle, 100.0) if sampled else saddle
    s = SampleAndHold(100.0, delay=0.01, limits=ActuatorLimits(f_max=4.0, M_max=(0.01, 0.01, 0.01)), noise=NOISE,
                      disturbance=Disturbance(load=(0.05, 0, 0), gust_load=(0, 0.1, 0), gust_start=0.3,
                                              random_load=0.05, seed=2), max_substep=5e-4)
    plant = hl.RotorQuadLoad(limits=hl.RotorLimits.from_hover(ratio=1.3), tau=0.015)
    a, _ = both(plant, ctrl, _start(plant), 1.0, s)
    assert a[3] is hl.Status.COMPLETED


def test_simulate_picks_the_compiled_flight_for_rotors(saddle):
    plant = hl.RotorQuadLoad()
    x0 = _start(plant)
    auto = hl.fly(plant, saddle, x0, 1.0, control_rate=100)
    python = hl.fly(plant, saddle, x0, 1.0, control_rate=100, integrator="python")
    assert auto.settings["integrator"] == "sample-and-hold RK4, compiled"
    assert python.settings["integrator"] == "sample-and-hold RK4"
    bound = run_roundoff(python)  # the same operations in C and in NumPy (tolerances.loop_roundoff)
    assert np.abs(auto.x - python.x).max() <= bound
    # the tension is a few operations of the state (m_L / m (-f (p, R e3) + m_B l |omega|^2)), condition ~10
    np.testing.assert_allclose(auto.tension, python.tension, rtol=0, atol=10 * bound * max(1.0, float(np.abs(python.tension).max())))


def test_the_monitors_computed_in_c_for_rotors_are_the_watchs(saddle):
    """The tension the C loop computes for a rotor plant takes the applied thrust A t of the
    rotor states (RotorQuadLoad.monitor_values), with the drag's forces."""
    plant = hl.RotorQuadLoad(limits=hl.RotorLimits.from_hover(ratio=1.2))
    ctrl = measured_controller(plant, saddle)
    s = SampleAndHold(100.0, aero=AERO)
    plan = plan_flight(plant, ctrl, _start(plant), 1.0, s, singular_margin=1e-6)
    n = plan.n_int
    T, X, U, FR = np.empty(n + 1), np.empty((n + 1, 23)), np.empty((n, 4)), np.zeros((n + 1, 6))
    G = np.empty((n + 1, plan.n_monitors))
    code, _, n_saved, _ = plan.module.fly(plan.x0, plan.fc, plan.ctx, plan.noise, plan.table, T, X, U, FR, G)
    assert code == 0 and n_saved == n + 1
    watch = Watch(plant, ctrl, plant_monitor=lambda t, x, u: plant.monitor_values(
        t, x, u, forces=total_forces(None, AERO, plant, t, x)))
    assert G.shape[1] == len(watch.specs) == 7
    for k in range(n + 1):
        want = watch.values(T[k], X[k], U[max(k - 1, 0)], ctrl.evaluate_fast(T[k], X[k]))
        # the monitors are the law's and the plant's products and quotients (none near 0 here): the C's and
        # NumPy's rounding, LAW_ROUNDOFF of each one's size
        np.testing.assert_allclose(G[k], want, rtol=LAW_ROUNDOFF, atol=0)


# ---------------------------------------------------------------- drag and wind
WINDS = {
    "still air": hl.Aerodynamics(),
    "constant": hl.Aerodynamics(wind=hl.Wind(mean=(2.0, -1.0, 0.3))),
    "gust": hl.Aerodynamics(wind=hl.Wind(gust=(0.0, 3.0, 0.5), gust_start=0.2, gust_duration=0.4), rotor_drag=0.0),
    "dryden": hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden(severity="light", seed=1, duration=1.0))),
    "everything": AERO,
}


@pytest.mark.parametrize("name", sorted(WINDS))
def test_drag_and_wind_fly_as_the_python_loop(saddle, name):
    a, _ = both(MODEL, saddle, reference_state(hl.Saddle(7.0), 0.0), 1.0, SampleAndHold(100.0, aero=WINDS[name]))
    assert a[3] is hl.Status.COMPLETED


def test_wind_on_rotors_with_forces_and_noise(saddle):
    s = SampleAndHold(100.0, aero=AERO, noise=NOISE, disturbance=Disturbance(random_load=0.05, random_hold=0.05,
                                                                             seed=5))
    plant = hl.RotorQuadLoad()
    a, _ = both(plant, saddle, _start(plant), 2.0, s)
    assert a[3] is hl.Status.COMPLETED
    still = run_sampled(plant, measured_controller(plant, saddle), _start(plant), 2.0, SampleAndHold(100.0), **KW)
    assert np.abs(a[1] - still[1]).max() > 1e-3  # the wind moved it


def test_the_dryden_series_is_interpolated_as_in_python(saddle):
    """A turbulence on a coarse grid (dt = 0.037 s, off the control instants): the linear
    interpolation between its points is C's as Python's."""
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(0.0, 1.0, 0.0), turbulence=hl.Dryden(
        severity="severe", seed=9, duration=1.5, dt=0.037)))
    both(MODEL, saddle, reference_state(hl.Saddle(7.0), 0.0), 1.5, SampleAndHold(100.0, aero=aero))


def test_a_turbulence_shorter_than_the_run_is_refused_by_both_loops(saddle):
    aero = hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden(duration=0.5)))
    x0 = reference_state(hl.Saddle(7.0), 0.0)
    for integrator in ("python", "compiled"):
        with pytest.raises(hl.InvalidInputError, match=r"raise Dryden\(duration=...\)"):
            hl.fly(MODEL, saddle, x0, 1.0, control_rate=100, aero=aero, integrator=integrator)


def test_batched_flights_with_wind_are_the_single_flights(saddle):
    s = SampleAndHold(100.0, aero=AERO, disturbance=Disturbance(random_load=0.05, seed=1))
    x0 = np.tile(reference_state(hl.Saddle(7.0), 0.0), (3, 1))
    res = hl.simulate_batch(saddle, x0, 1.0, s, disturbance_seeds=[1, 2, 3], trajectories=True)
    assert all(res.completed)
    import dataclasses
    for i, seed in enumerate([1, 2, 3]):
        one = run_held_compiled(MODEL, saddle, x0[i], 1.0,
                                dataclasses.replace(s, disturbance=dataclasses.replace(s.disturbance, seed=seed)), **KW)
        np.testing.assert_array_equal(res.trajectories[i][1], one[1])
        F_L, F_B = total_forces(s.disturbance.__class__(random_load=0.05, seed=seed), AERO, MODEL, one[0], one[1])
        tension = MODEL.monitor_values(one[0], one[1], one[2][np.maximum(np.arange(len(one[0])) - 1, 0)],
                                       forces=(F_L, F_B))
        # the tension's ~50 operations (R e3, p', the forces), condition 10 (m_B l |p'|^2 - f (p, R e3) cancels)
        assert abs(res.min_tension[i] - tension.min()) <= roundoff(50, condition=10, scale=max(1.0, np.abs(tension).max()))


# ---------------------------------------------------------------- the Python loop's hold in C
@pytest.mark.parametrize("plant", [hl.QuadLoad(), hl.RotorQuadLoad(limits=None), hl.RotorQuadLoad(),
                                   hl.RotorQuadLoad(limits=hl.RotorLimits.from_hover(ratio=1.1, t_min=0.2))],
                         ids=["quadload", "rotors", "rotor limits", "rotor limits, t_min"])
@pytest.mark.parametrize("forces", ["aero", "disturbance", "both", "none"])
def test_the_c_hold_of_rotors_and_drag_is_the_python_hold(plant, forces):
    """The Python loop's hold (compiled_hold, for any controller) of a rotor plant and with drag
    and wind: 60 random periods (states off the manifold's neighbourhood, thrusts, commands that
    saturate, start times in and around the gust, spans, substeps) against hold_interval on the
    Python right-hand side: equal to rounding, roundoff(4 n PLANT_OPERATIONS) of max(1, max|x|)
    for n substeps (measured 2e-16 relative: the BLAS products)."""
    rng = np.random.default_rng(zlib.crc32(f"{plant!r} {forces}".encode()))  # seeded per case
    aero = AERO if forces in ("aero", "both") else None
    dist = Disturbance(load=(0.1, 0, 0), random_load=0.1, random_hold=0.05, seed=3) \
        if forces in ("disturbance", "both") else None
    hold, rhs = compiled_hold(plant, dist, 2.0, aero), held_rhs(plant, dist, aero)
    assert hold is not None
    for _ in range(60):
        x = normalize_state(np.concatenate([rng.normal(size=13), rng.normal(size=3), rng.normal(size=3)]))
        if plant.state_dim == 23:
            x = np.concatenate([x, rng.uniform(0.0, 1.2, 4)])
        u = np.array([rng.uniform(0.0, 6.0), *rng.normal(0.0, 0.1, 3)])
        t, span, n = rng.uniform(0.0, 1.5), rng.uniform(1e-3, 0.02), int(rng.integers(1, 8))
        xc, ok = hold(x, u, t, span, n)
        xp, ok_p = hold_interval(rhs, x, u, t, span / n, n)
        assert ok and ok_p
        # the same operations but BLAS's products (A t, A^-1 u, the wind axes): n RK4 substeps of 4 right-hand
        # sides each, PLANT_OPERATIONS apiece, for entries up to max(1, max|x|) (measured 2e-16 relative)
        assert np.abs(xc - xp).max() <= roundoff(4 * n * PLANT_OPERATIONS, scale=max(1.0, np.abs(xp).max()))


def test_the_robust_law_on_rotors_in_wind_takes_the_c_hold():
    """The robust law flies in the Python loop only; its hold of the rotor plant with drag and
    wind is C: the same run as the Python hold's to 1e-9."""
    model, ref = hl.QuadLoad(), hl.Saddle(12.0)
    plant = hl.RotorQuadLoad()
    x0 = _start(plant, ref)
    s = SampleAndHold(100.0, aero=AERO)
    ctrl = measured_controller(plant, hl.robust_controller(model, ref, 100.0))
    a = run_sampled(plant, ctrl, x0, 1.0, s, python_hold=True, **KW)
    b = run_sampled(plant, ctrl, x0, 1.0, s, **KW)
    assert_same_run(a, b)
    assert a[3] is hl.Status.COMPLETED


# ---------------------------------------------------------------- what is still refused
def test_what_the_compiled_flight_cannot_fly_says_why(saddle, double_integrator):
    s = SampleAndHold(100.0)
    plant = hl.RotorQuadLoad()
    assert held_compiled_unavailable(plant, saddle, s) is None
    assert held_compiled_unavailable(plant, measured_controller(plant, saddle), s) is None
    geo = GeometricController(MODEL, hl.Saddle(7.0))
    assert "GeometricController has none" in held_compiled_unavailable(plant, measured_controller(plant, geo), s)
    py = hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="python")
    assert "Python backend" in held_compiled_unavailable(plant, measured_controller(plant, py), s)
    _, own = double_integrator
    assert "RotorQuadLoad" in held_compiled_unavailable(plant, own, s)
    with pytest.raises(hl.InvalidInputError, match="integrator='compiled': .*GeometricController has none"):
        hl.fly(plant, geo, _start(plant), 0.1, control_rate=100, integrator="compiled")
    with pytest.raises(hl.InvalidInputError, match="without control_rate"):
        hl.simulate(plant, saddle, _start(plant), 0.1, integrator="compiled")
