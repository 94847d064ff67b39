"""Defects found by the reviews of the compiled flight (issue #14), each pinned by a test."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import hierlin as hl
from hierlin.sim.conditions import ActuatorLimits, Disturbance
from hierlin.sim.conditions import MAX_SAMPLES, SampleAndHold
from hierlin.sim.flight import held_compiled_unavailable
from tolerances import law_roundoff, run_roundoff

MODEL = hl.QuadLoad()
X0 = hl.paper_initial_state()


@pytest.fixture(scope="module")
def ctrl():
    return hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="compiled")


def test_a_new_seed_is_a_new_table_and_the_callers_disturbance_is_untouched(ctrl):
    d = Disturbance(random_load=0.1, seed=0)
    d.forces(0.15)
    d2 = dataclasses.replace(d, seed=1)
    np.testing.assert_array_equal(d2.forces(0.15)[0], Disturbance(random_load=0.1, seed=1).forces(0.15)[0])
    assert not np.array_equal(d2.forces(0.15)[0], d.forces(0.15)[0])
    # a batch flight with its own disturbance seed is its single flight, in C and in Python
    mk = lambda s: Disturbance(random_load=0.3, random_drone=0.3, random_hold=0.002, seed=s)  # noqa: E731
    lim = ActuatorLimits(f_max=0.5)  # the flights end early: their last period is finished in Python
    dist = mk(0)
    r = hl.simulate_batch(ctrl, np.stack([X0, X0]), 1.0, SampleAndHold(100.0, limits=lim, disturbance=dist),
                          disturbance_seeds=[0, 1])
    for k in (0, 1):
        b = hl.simulate(MODEL, ctrl, X0, 1.0, integrator="python",
                        sampling=SampleAndHold(100.0, limits=lim, disturbance=mk(k)))
        np.testing.assert_array_equal(r.x_final[k], b.x_final)
        assert r.status[k] is b.status
    assert dist._table.keys() <= set(range(0, 501)) and dist == mk(0)
    fresh = hl.simulate(MODEL, ctrl, X0, 0.3, sampling=SampleAndHold(100.0, disturbance=mk(0)), integrator="python")
    again = hl.simulate(MODEL, ctrl, X0, 0.3, sampling=SampleAndHold(100.0, disturbance=dist))
    # the C flight and the Python loop: the same operations, rounded otherwise (tolerances.run_roundoff)
    np.testing.assert_allclose(again.x, fresh.x, rtol=0, atol=run_roundoff(fresh))


def test_a_very_short_random_hold_is_left_to_the_python_loop(ctrl):
    s = SampleAndHold(100.0, disturbance=Disturbance(random_load=0.01, random_hold=2e-6))
    why = held_compiled_unavailable(MODEL, ctrl, s, 0.5)
    assert why and "random_hold" in why and "integrator='python'" in why
    assert held_compiled_unavailable(MODEL, ctrl, s) is None  # without a length nothing is drawn
    res = hl.simulate(MODEL, ctrl, X0, 0.2, sampling=s)
    assert res.settings["integrator"] == "sample-and-hold RK4"
    with pytest.raises(hl.InvalidInputError, match="random_hold"):
        hl.simulate_batch(ctrl, X0, 0.5, s)


def test_work_and_memory_are_checked_before_any_allocation(ctrl):
    with pytest.raises(hl.InvalidInputError, match="samples .one per control instant"):
        hl.simulate_batch(ctrl, X0, 1e9, SampleAndHold(100.0))
    with pytest.raises(hl.InvalidInputError, match="control_rate"):
        hl.fly(MODEL, ctrl, X0, 2e4, control_rate=100.0)
    with pytest.raises(hl.InvalidInputError, match="dt do not apply"):
        hl.fly(MODEL, ctrl, X0, 1.0, control_rate=100.0, dt=0.05)
    from hierlin.studies.montecarlo import MonteCarloSpec

    with pytest.raises(hl.InvalidInputError, match="each sample's flight"):
        MonteCarloSpec(t_end=1e9)
    with pytest.raises(hl.InvalidInputError, match="each sample's flight"):
        MonteCarloSpec(rate=1e9)
    assert MAX_SAMPLES == 1_000_000


def test_control_unchecked_of_a_batch_is_the_batch_on_both_backends(ctrl):
    py = hl.HierarchicalController(MODEL, hl.Saddle(7.0), backend="python")
    X = np.stack([X0, X0 + np.eye(19)[7] * 0.1, X0 + np.eye(19)[8] * 0.1])
    a, b = ctrl.control_unchecked(0.3, X), py.control_unchecked(0.3, X)
    assert a.shape == b.shape == (3, 4)
    np.testing.assert_allclose(a, b, rtol=0, atol=law_roundoff(b))  # the law's C and Python
    with pytest.raises(Exception):  # noqa: B017 - the general path's own error, never row 0 of a longer vector
        ctrl.control_unchecked(0.3, np.append(X0, 123.0))


def test_the_results_tension_is_the_monitor_the_held_loop_watches(ctrl):
    for d in (None, Disturbance(load=(0.05, 0, 0)), Disturbance(drone=(0, 0, -0.5))):
        s = SampleAndHold(200.0, disturbance=d)
        res = hl.simulate(MODEL, ctrl, X0, 2.0, sampling=s)
        batch = hl.simulate_batch(ctrl, X0, 2.0, s)
        assert res.tension.min() == batch.min_tension[0]


def test_a_sampled_data_law_flies_at_its_own_rate_only(ctrl):
    sd = hl.SampledDataController(ctrl, rate=200.0)
    with pytest.raises(hl.InvalidInputError, match="rate = 200 Hz"):
        hl.fly(MODEL, sd, X0, 0.5, control_rate=500.0)
    with pytest.raises(hl.InvalidInputError, match="rate = 200 Hz"):
        hl.simulate_batch(sd, X0, 0.5, SampleAndHold(500.0))
    with pytest.warns(RuntimeWarning, match="control_rate=200"):
        hl.simulate(MODEL, sd, X0, 0.05)


def test_steps_after_a_handoff_count_as_a_scipy_run_counts_them(ctrl):
    a = hl.fly(MODEL, ctrl, X0, 21.0, rtol=1e-3, atol=1e-6, integrator="python")
    b = hl.fly(MODEL, ctrl, X0, 21.0, rtol=1e-3, atol=1e-6)
    assert a.status is b.status
    if b.settings["handoff_t"] is not None:
        assert abs(a.n_steps - b.n_steps) <= 3, (a.n_steps, b.n_steps)


def test_a_start_where_not_even_the_raw_law_evaluates_is_a_status_in_every_loop():
    """beta1 = 0 exactly (p horizontal): the SciPy loop's attempt to name the monitors raised
    SingularStateError out of simulate(); every loop now ends with SINGULAR_BETA1 at t = 0."""
    lvl = np.zeros(19)
    lvl[0] = lvl[13] = 1.0
    c = hl.HierarchicalController(MODEL, hl.Hover(), backend="compiled")
    for kw in ({}, {"integrator": "python"}, {"control_rate": 100.0}, {"control_rate": 100.0, "integrator": "python"}):
        r = hl.fly(MODEL, c, lvl, 1.0, **kw)
        assert r.status is hl.Status.SINGULAR_BETA1 and r.t_final == 0.0, (kw, r.message)
