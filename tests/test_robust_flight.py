"""The robust law in the compiled flight (codegen/flight_loop.c with robust_glue.c's hooks): the
Python loop's flight, bit for bit — the same law's C steps in both, the plant's hold is the same
C (plant.c), the monitors are the same arithmetic — for single flights (the law's own state
stepped, so ``law.state`` after the flight is the Python loop's), for the flights of a batch
(each its own state) and for a flight that stops (the Python loop flies it again from the start
and says why)."""

import numpy as np
import pytest

import hierlin as hl
from hierlin import QuadLoad, QuadLoadParams, Saddle, paper_initial_state
from hierlin.sim.batch import simulate_batch

MODEL = QuadLoad()
HEAVY = QuadLoad(QuadLoadParams(m_L=0.3))

#: (plant, reference, law options, loop keywords, t_end): the conditions of the held loop that
#: the C flight takes over (mismatch, noise, delay, limits, forces), and a flight that stops
#: (T = 5 s is below the saddle's critical period: det beta2 changes sign at 1.97 s).
RUNS = {
    "nominal": (MODEL, Saddle(7.0), {}, {}, 2.0),
    "mismatch, noise, delay, limits, push": (
        HEAVY, Saddle(7.0), dict(delay=0.02, observer_bandwidth=20.0, limits=hl.ActuatorLimits(f_max=40.0)),
        dict(delay=0.02, limits=hl.ActuatorLimits(f_max=40.0),
             noise=hl.MeasurementNoise(position=5e-4, attitude=2e-4, seed=3),
             disturbance=hl.Disturbance(load=(0.3, 0.0, 0.0), random_load=0.2, seed=5)), 2.0),
    "stops singular": (MODEL, Saddle(5.0), {}, {}, 3.0),
}


def _law(ref, **opts):
    law = hl.robust_controller(MODEL, ref, 100.0, **opts)
    assert law.backend == "compiled" and law.flight_kernel() is not None
    return law


def _same_state(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if a[k] is None:
            assert b[k] is None, k
        else:
            np.testing.assert_array_equal(np.asarray(b[k]), np.asarray(a[k]), err_msg=k)


@pytest.mark.parametrize("key", list(RUNS))
def test_the_c_flight_is_the_python_loop_bit_for_bit(key):
    plant, ref, opts, cond, t_end = RUNS[key]
    law = _law(ref, **opts)
    rc = hl.fly(plant, law, paper_initial_state(), t_end, control_rate=100, **cond)
    after_c = law.state
    rp = hl.fly(plant, law, paper_initial_state(), t_end, control_rate=100, integrator="python", **cond)
    assert rc.settings["integrator"].endswith("compiled") and not rp.settings["integrator"].endswith("compiled")
    assert (rc.status, rc.message, rc.t_final) == (rp.status, rp.message, rp.t_final)
    np.testing.assert_array_equal(rc.t, rp.t)
    np.testing.assert_array_equal(rc.x, rp.x)
    np.testing.assert_array_equal(rc.u, rp.u)
    _same_state(after_c, law.state)
    if key == "stops singular":
        assert rc.status is hl.Status.SINGULAR_DECOUPLING and rc.t_final < t_end
    else:
        assert rc.ok, rc.message
        assert after_c["t"] == pytest.approx(t_end - 0.01)


def test_a_batch_of_robust_flights_is_each_single_flight_and_leaves_the_law_alone():
    law = _law(Saddle(7.0), observer_bandwidth=20.0)
    x0 = paper_initial_state()
    X0 = np.array([x0, x0, x0])
    X0[1, 7] += 0.05
    X0[2, 8] -= 0.05
    noise = hl.MeasurementNoise(position=5e-4, attitude=2e-4, seed=0)
    cond = hl.SampleAndHold(100.0, noise=noise)
    params = [MODEL.params, HEAVY.params, MODEL.params]
    hl.fly(MODEL, law, x0, 0.5, control_rate=100)
    before = law.state
    batch = simulate_batch(law, X0, 1.5, cond, params=params, noise_seeds=[0, 1, 2], trajectories=True, nthreads=2)
    _same_state(before, law.state)
    for i in range(3):
        single = hl.simulate(QuadLoad(params[i]), law, X0[i], 1.5,
                             sampling=hl.SampleAndHold(100.0, noise=hl.MeasurementNoise(
                                 position=5e-4, attitude=2e-4, seed=i)))
        assert batch.status[i] is single.status
        T, X, U = batch.trajectories[i]
        np.testing.assert_array_equal(T, single.t)
        np.testing.assert_array_equal(X, single.x)
        np.testing.assert_array_equal(U, single.u)


def test_the_c_entry_points_refuse_what_is_not_a_flight_of_this_law():
    """A plan too short for this build, a read-only ctx that a single flight would step, monitors
    that do not fit G, a negative delay: ValueErrors from the C, not reads or writes past a
    buffer (each crashed the interpreter or wrote into an immutable buffer before)."""
    from hierlin.codegen.abi import FLIGHT_LAYOUT as L
    from hierlin.sim.flight import plan_flight

    law = _law(Saddle(7.0))
    module, ctx = law.kernel_handle()
    plan = plan_flight(MODEL, law, paper_initial_state(), 0.5, hl.SampleAndHold(100.0))
    n, nm = plan.n_int, plan.n_monitors

    def fly(fc=plan.fc, ctx=ctx):
        T, X, U, G = np.empty(n + 1), np.empty((n + 1, 19)), np.empty((n, 4)), np.empty((n + 1, nm))
        return module.fly(plan.x0, fc, ctx, None, None, T, X, U, None, G)

    assert fly()[0] == 0
    with pytest.raises(ValueError, match="plan"):
        fly(ctx=np.array([1.0]))
    with pytest.raises(ValueError, match="plan"):
        module.step(np.array([1.0]), np.zeros(module.state_size()), np.zeros(module.state_size()), 0.0,
                    paper_initial_state(), np.empty(4))
    frozen = ctx.copy()
    frozen.setflags(write=False)
    with pytest.raises(ValueError, match="read-only"):
        fly(ctx=frozen)
    for field, value, why in (("n_monitors", nm - 1, "n_monitors"), ("delay", -1.0, "delay"), ("dt", 0.0, "dt")):
        fc = plan.fc.copy()
        fc[L[field]] = value
        with pytest.raises(ValueError, match=why):
            fly(fc=fc)


def test_a_batch_with_an_early_stop_leaves_the_law_as_it_found_it():
    """A flight of the batch that stops early (T = 5 s: det beta2 at 1.97 s) is flown again by the
    Python loop with the law itself; the law's state after the batch is the one before it (the
    law's snapshot and restore), and the stopped flight is the single flight."""
    law = _law(Saddle(5.0))
    x0 = paper_initial_state()
    hl.fly(MODEL, law, x0, 0.37, control_rate=100)
    before = law.snapshot()
    batch = simulate_batch(law, np.array([x0, x0]), 3.0, hl.SampleAndHold(100.0), trajectories=True, nthreads=2)
    assert batch.status[0] is hl.Status.SINGULAR_DECOUPLING
    after = law.snapshot()
    assert after.keys() == before.keys()
    for k in before:
        if k in ("meas", "inputs"):
            assert len(after[k]) == len(before[k])
            for a, b in zip(after[k], before[k]):
                for ai, bi in zip(a, b):
                    np.testing.assert_array_equal(ai, bi, err_msg=k)
        else:
            np.testing.assert_array_equal(np.asarray(after[k], dtype=object), np.asarray(before[k], dtype=object),
                                          err_msg=k)
    single = hl.simulate(MODEL, law, x0, 3.0, sampling=hl.SampleAndHold(100.0))
    T, X, U = batch.trajectories[0]
    assert single.status is batch.status[0]
    np.testing.assert_array_equal(X, single.x)
