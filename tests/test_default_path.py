"""The default simulate() is the compiled loop wherever it can fly the case (issue #14 item 1),
with the SciPy loop's outputs: the same sample times, states from the dense output of its steps,
u, xi, the linear responses and the deviations, the same statuses and stop times. The SciPy loop
(integrator="python") is the reference.

Tolerances (:func:`_bounds`): both loops are DOP853 with SciPy's step-size control at rtol
1e-10, atol 1e-12. Where they take the same steps (the same count of accepted steps) the
compiled loop differs from SciPy's by rounding only (a step h computed as (t + h) - t in SciPy,
as h in C, the C kernel's law against NumPy's): tolerances.run_roundoff of the run, 3e-10..6e-9
here (measured 1e-15..2e-12). Where a rounding flips an accept/reject decision (the Step's jet
has kinks at t0 and t0 + duration; measured 133 against 130 steps, 6e-10 apart) or the event's
step, the two are each within their error control of the exact closed loop:
2 run_ode_bound + run_roundoff. The law's values (u, xi, the tension) carry a state's difference
amplified by LAW_CONDITION plus their own rounding (law_roundoff). Any of these still fails on a
wrong sample (one from the wrong step, or interpolated at the wrong time, is off by
~h |x'| ~ 1e-3).
"""

from __future__ import annotations

import numpy as np
import pytest

import hierlin as hl
from conftest import SHIPPED_REFERENCES
from hierlin.quadload.flatness import reference_state
from tolerances import LAW_CONDITION, law_roundoff, run_ode_bound, run_roundoff

MODEL = hl.QuadLoad()
P = MODEL.params

REFERENCES = SHIPPED_REFERENCES

pytestmark = pytest.mark.skipif(not hl.codegen.build.compiler_available(), reason="needs a C compiler")


#: The stops' root search (hierlin.sim.events: brentq with xtol=1e-12, rtol=1e-15): each run's
#: stop is within XTOL + RTOL t of the root of its own dense output.
XTOL, RTOL = 1e-12, 1e-15  # tol: the settings of the root search, each run's location error

#: A difference dx of the two dense outputs moves a monitor g's crossing by |grad g|_1 dx / |g'|:
#: at these runs' stops |grad g|_1 / |g'| is 0.38 s (R(3,3) at 7.4 /s), 0.01..0.04 s (the
#: tension at 7..28 N/s) and 0.26 s (det beta2); 1 s (a property of the flown trajectories, not
#: of the rounding).
STOP_SECONDS = 1.0


def _bounds(a, b):
    """(states, stop time) bounds of the SciPy run a and the compiled run b (module docstring):
    rounding where they take the same steps, else the two error controls'; the stop instants
    each to the root search's tolerance, moved by the states' difference over the monitor's
    rate."""
    bound_x = run_roundoff(a)
    if a.n_steps != b.n_steps:
        bound_x += run_ode_bound(a, factor=2)
    return bound_x, 2 * (XTOL + RTOL * a.t_final) + STOP_SECONDS * bound_x


def _law_bound(bound_x, values):
    """A law's output (u, xi, the tension) of states that differ by bound_x: the law's
    sensitivity LAW_CONDITION times it plus its own rounding (law_roundoff)."""
    return LAW_CONDITION * bound_x + law_roundoff(values)


def _same_outputs(a, b, *, upto=None):
    """``upto``: compare the law's values on the samples before it only (at a located stop next
    to a singular condition the input grows like 1 / margin: compared relative there)."""
    assert a.status is b.status, (a.message, b.message)
    bound_x, bound_t = _bounds(a, b)
    n = upto if upto is not None else len(a.t)
    np.testing.assert_array_equal(a.t[:n], b.t[:n])
    stopped = a.status is not hl.Status.COMPLETED  # then the stop is the last sample
    np.testing.assert_allclose(b.x[:len(a.t) - stopped], a.x[:len(a.t) - stopped], rtol=0, atol=bound_x)
    if stopped:  # the stop, moved along x' by the difference of the instants
        speed = np.abs(MODEL.dynamics(a.x_final, a.u[-1])).max()
        np.testing.assert_allclose(b.x[-1], a.x[-1], rtol=0, atol=bound_x + speed * bound_t)
    np.testing.assert_allclose(b.u[:n], a.u[:n], rtol=0, atol=_law_bound(bound_x, a.u[:n]))
    assert len(a.xi) == len(b.xi)
    for xa, xb in zip(a.xi, b.xi):
        np.testing.assert_allclose(xb[:n], xa[:n], rtol=0, atol=_law_bound(bound_x, xa[:n]))
    # the linear responses: exp((A + BF) t) xi(0), the same NumPy operations on xi(0), which the
    # C kernel or the generated Python evaluated from the same x0 (LAW_ROUNDOFF)
    linear_bound = max([law_roundoff(la) for la in a.linear], default=0.0)
    for la, lb in zip(a.linear, b.linear):
        np.testing.assert_allclose(lb[:n], la[:n], rtol=0, atol=linear_bound)
    if a.deviation is not None:  # h - L: h the load's position, a state, L the linear response
        np.testing.assert_allclose(b.deviation[:n], a.deviation[:n], rtol=0, atol=bound_x + linear_bound)
    np.testing.assert_allclose(b.tension[:n], a.tension[:n], rtol=0, atol=_law_bound(bound_x, a.tension[:n]))
    assert abs(a.t_final - b.t_final) <= bound_t


def test_the_default_is_the_compiled_loop_with_the_scipy_loops_samples(flight):
    _, _, ctrl, x0 = flight
    a = hl.simulate(MODEL, ctrl, x0, 5.0, integrator="python")
    b = hl.simulate(MODEL, ctrl, x0, 5.0)
    assert b.settings["integrator"] == "compiled" and a.settings["integrator"] == "python"
    assert b.settings["handoff_t"] is None and b.status is hl.Status.COMPLETED
    assert b.settings["dt"] == a.settings["dt"] == 0.01
    _same_outputs(a, b)


def test_paper_run_by_default_equals_the_scipy_loop(paper_run, ctrl7, model):
    b = hl.simulate(model, ctrl7, hl.paper_initial_state(), t_end=21.0)
    assert b.settings["integrator"] == "compiled"
    # the same step-size control; a step whose error estimate sits at the acceptance threshold may be
    # accepted by one loop's rounding and rejected by the other's (the Step flight: 133 vs 130 steps here),
    # so the counts agree to a few steps, not exactly, on every machine
    assert abs(b.n_steps - paper_run.n_steps) <= max(3, paper_run.n_steps // 50)
    _same_outputs(paper_run, b)
    # h - L is the integration's error (the exact closed loop has h = L): its error control's bound
    assert np.all(b.max_deviation <= run_ode_bound(b))


@pytest.mark.parametrize("t_eval", [
    np.array([0.0, 0.013, 0.5, 0.50001, 1.7, 2.9999, 3.0]),   # uneven, two within one step
    np.array([0.25, 1.0, 2.0]),                               # not starting at 0
    np.array([3.0]),                                          # t_end alone
    np.linspace(0.0, 3.0, 7),                                 # coarser than the steps
])
def test_any_t_eval(t_eval, ctrl7, model):
    x0 = hl.paper_initial_state()
    a = hl.simulate(model, ctrl7, x0, 3.0, t_eval=t_eval, integrator="python")
    b = hl.simulate(model, ctrl7, x0, 3.0, t_eval=t_eval)
    assert b.settings["integrator"] == "compiled"
    _same_outputs(a, b)


def test_an_event_is_located_as_the_scipy_loop_locates_it(model):
    """Saddle(6) from eq. (18): R(3,3) reaches zero at 2.64 s — located on the SciPy loop's dense
    output after the handoff; the samples before it come from the C loop."""
    c = hl.HierarchicalController(model, hl.Saddle(6.0), backend="compiled")
    x0 = hl.paper_initial_state()
    a = hl.simulate(model, c, x0, 6.0, integrator="python")
    b = hl.simulate(model, c, x0, 6.0)
    assert a.status is hl.Status.SINGULAR_DECOUPLING and "R(3,3)" in b.message
    assert b.settings["handoff_t"] is not None and 0 < b.settings["handoff_t"] < b.t_final
    _same_outputs(a, b, upto=len(a.t) - 1)
    # the stop itself: each run puts R(3,3) at its level 1e-6 to the root search's XTOL at
    # |R(3,3)'| = 7.4 /s, so R(3,3) differs by <= 2 XTOL 7.4 = 1.5e-11, 1.5e-5 of the level: the
    # entries that grow like 1 / R(3,3) differ by that relative (measured 7.9e-6; rtol 1e-4 kept),
    # and by the law's bound of the states' difference (atol) through their regular factor
    bound_x, bound_t = _bounds(a, b)
    np.testing.assert_allclose(b.u[-1], a.u[-1], rtol=1e-4, atol=_law_bound(bound_x, a.u[-1]))
    speed = np.abs(model.dynamics(a.x_final, a.u[-1])).max()
    np.testing.assert_allclose(b.x_final, a.x_final, rtol=0, atol=bound_x + speed * bound_t)
    assert b.t[-1] == b.t_final and not np.any(np.diff(b.t) <= 0)


@pytest.mark.parametrize("duration", [0.8, 1.5, 2.0])
def test_a_fast_descent_ends_alike(duration):
    """A descent faster than free fall: the cable goes slack, or det beta2 dips to its margin
    first (1.5 s: inside one long SciPy step; the handoff goes on with the C loop's step, so the
    SciPy loop after it takes the steps a SciPy run takes)."""
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -3.0), t0=0.2, duration=duration)
    c = hl.HierarchicalController(MODEL, ref, backend="compiled")
    x0 = reference_state(ref, 0.0, P)
    a = hl.simulate(MODEL, c, x0, 2.0, integrator="python")
    b = hl.simulate(MODEL, c, x0, 2.0)
    assert a.status in (hl.Status.SLACK_CABLE, hl.Status.SINGULAR_DECOUPLING), a.message
    assert b.settings["handoff_t"] is not None
    _same_outputs(a, b, upto=len(a.t) - 1)


def test_fuzzed_starts_end_alike():
    """Starts off the reference (some end singular within the second): the same statuses, stop
    times and samples."""
    rng = np.random.default_rng(3)
    ctrl = hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="compiled")
    for _ in range(8):
        x = hl.paper_initial_state()
        x[7:13] += rng.normal(size=6) * 0.5
        x[16:19] += np.cross(x[13:16], rng.normal(size=3)) * 0.5
        a = hl.simulate(MODEL, ctrl, x, 1.0, integrator="python")
        b = hl.simulate(MODEL, ctrl, x, 1.0)
        assert a.status is b.status, (a.message, b.message)
        bound_x, bound_t = _bounds(a, b)
        assert len(a.t) == len(b.t) and abs(a.t_final - b.t_final) <= bound_t
        np.testing.assert_allclose(b.x[:-1], a.x[:-1], rtol=0, atol=bound_x)


def test_the_default_falls_back_to_the_scipy_loop_where_the_compiled_one_cannot_fly():
    """No kernel, a baseline, a mismatched plant, another method: the SciPy loop, bit for bit
    what integrator='python' gives, and the settings say so."""
    ref = hl.Hover((0.2, 0.0, 0.1))
    x0 = hl.hover_state([0, 0, 0])
    cases = [
        (MODEL, hl.HierarchicalController(MODEL, ref, backend="python"), {}),
        (MODEL, hl.GeometricController(MODEL, ref), {}),
        (hl.QuadLoad(hl.QuadLoadParams(m_L=0.12)), hl.HierarchicalController(MODEL, ref, backend="compiled"), {}),
        (MODEL, hl.HierarchicalController(MODEL, ref, backend="compiled"), {"method": "RK45"}),
    ]
    for plant, ctrl, kw in cases:
        a = hl.fly(plant, ctrl, x0, 0.5, **kw)
        b = hl.fly(plant, ctrl, x0, 0.5, integrator="python", **kw)
        assert a.settings["integrator"] == "python", (ctrl, kw)
        np.testing.assert_array_equal(a.x, b.x)
        assert a.status is b.status
    with pytest.raises(hl.InvalidInputError, match="'auto', 'python' or 'compiled'"):
        hl.simulate(MODEL, cases[0][1], x0, 0.5, integrator="fast")


def test_sample_and_hold_defaults_to_the_compiled_flight():
    """control_rate with noise, limits, forces and a 20 % heavier load: flown in C by default,
    the Python RK4 loop's samples to rounding (the same operations in another order:
    tolerances.run_roundoff, 1.9e-9 for its 200 periods and 8,000 right-hand sides, measured
    0), the same status; a baseline falls
    back to the Python loop, and integrator='compiled' refuses it with the reason."""
    from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold

    ref = hl.Saddle(7.0)
    ctrl = hl.HierarchicalController(MODEL, ref, backend="compiled")
    plant = hl.QuadLoad(hl.QuadLoadParams(m_L=1.2 * P.m_L))
    x0 = reference_state(ref, 0.0, P, offset=(0.05, 0.0, -0.05))
    sampling = SampleAndHold(100.0, limits=ActuatorLimits(f_max=6.0, M_max=(0.05, 0.05, 0.02)),
                             noise=MeasurementNoise(position=1e-3, velocity=1e-3, seed=4),
                             disturbance=Disturbance(load=(0.01, 0.0, 0.0), random_load=0.005, seed=2))
    a = hl.simulate(plant, ctrl, x0, 2.0, sampling=sampling, integrator="python")
    b = hl.simulate(plant, ctrl, x0, 2.0, sampling=sampling)
    assert b.settings["integrator"] == "sample-and-hold RK4, compiled"
    assert a.settings["integrator"] == "sample-and-hold RK4"
    assert a.status is b.status and a.t_final == b.t_final
    np.testing.assert_array_equal(a.t, b.t)
    bound_x = run_roundoff(a)
    assert np.max(np.abs(b.x - a.x)) <= bound_x
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=_law_bound(bound_x, a.u))
    geo = hl.GeometricController(MODEL, ref)
    c = hl.fly(MODEL, geo, x0, 0.2, control_rate=100.0)
    assert c.settings["integrator"] == "sample-and-hold RK4"
    with pytest.raises(hl.InvalidInputError, match="integrator='compiled'.*GeometricController"):
        hl.fly(MODEL, geo, x0, 0.2, control_rate=100.0, integrator="compiled")
