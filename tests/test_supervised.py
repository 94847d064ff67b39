"""The supervised law (hierlin.control.supervised): the closed form from a later instant, the
capture test, the handover and the hand-back with hysteresis, the resets, the monitors the
loops watch, equality with the primary where it accepts the start, the capture of a 1.2 rad
swing, and bad inputs."""

import math

import numpy as np
import pytest
import scipy.linalg

import hierlin as hl
from hierlin.control.supervised import PRIMARY, RECOVERY
from hierlin.sim.conditions import ActuatorLimits
from hierlin.errors import InvalidInputError
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.state import rot_to_quat
from hierlin.studies.compare import _robust_run
from hierlin.studies.factories import make_controller
from tolerances import LAW_ROUNDOFF

REF = hl.Saddle(7.0)


@pytest.fixture(scope="module")
def law(model):
    return hl.supervised_controller(hl.robust_controller(model, REF, rate=100.0),
                                    hl.HoverLQR(model, REF, feedforward=True))


def _swung(angle):
    """The grid's swing start (compare._robust_run): on the reference, p tilted in x-z."""
    x = reference_state(REF, 0.0)
    p = np.array([math.sin(angle), 0.0, -math.cos(angle)])
    x[13:16] = p
    x[16:19] -= (x[16:19] @ p) * p
    return x


def test_closed_form_from_a_later_instant_is_the_closed_form_from_the_start(ctrl7):
    t = np.linspace(0.0, 6.0, 601)
    a = analytic_solution(ctrl7, hl.paper_initial_state(), t)
    k = 200  # t = 2 s
    b = analytic_solution(ctrl7, a.x[k], t[k:], t0=float(t[k]))
    # b's start a.x[k] goes back to xi through the law and forward through the flatness map: test_fuzz's
    # round trip, LAW_ROUNDOFF times its condition max(1, m g / f, m_L g / T)^3 (32 on this run), carried
    # over the 4 s by the chains' transient growth max ||exp((A + B F) s)|| (5.4, the 6-chains)
    P = ctrl7.model.params
    T = ctrl7.model.tension(a.x, a.u)
    kappa = float(np.max(np.maximum(1.0, np.maximum(P.m_total * P.g / a.u[:, 0], P.m_L * P.g / np.abs(T))) ** 3))
    growth = max(np.linalg.norm(scipy.linalg.expm(np.asarray(A, dtype=float) * s), 2)
                 for A in ctrl7.closed_loop for s in np.linspace(0.0, t[-1] - t[k], 81))
    tol = LAW_ROUNDOFF * kappa * growth
    np.testing.assert_allclose(b.x, a.x[k:], rtol=0, atol=tol * max(1.0, float(np.abs(a.x).max())))
    np.testing.assert_allclose(b.u, a.u[k:], rtol=0, atol=tol * max(1.0, float(np.abs(a.u).max())))
    with pytest.raises(InvalidInputError, match=r"t must be a 1-D array of finite times >= t0 = 2 s"):
        analytic_solution(ctrl7, a.x[k], t, t0=2.0)
    with pytest.raises(InvalidInputError, match="t0 must be a finite time"):
        analytic_solution(ctrl7, a.x[k], t, t0=float("nan"))


def test_capture_test(law):
    c = law.capture(0.0, hl.paper_initial_state())  # eq. (18): the robust gains were tuned for it
    assert c.accepted, c.why
    assert min(c.metrics["margins"].values()) >= law.margin and not c.metrics["violations"]
    assert law.capture(0.0, reference_state(REF, 0.0)).accepted
    far = law.capture(0.0, _swung(1.2))  # the necessary check
    assert not far.accepted and far.metrics is None and "swing 1.200 rad > 1 rad (capture_swing" in far.why
    # within capture_swing, but the closed form meets a singular condition (the thrust in the
    # cable's plane) or asks for more moment than the limits give
    sing = law.capture(0.0, _swung(1.0))
    assert not sing.accepted and "closed form meets pRe3" in sing.why, sing.why
    assert law.capture(0.0, _swung(0.2)).accepted  # no limits given: regular with the margins
    limits = ActuatorLimits(f_max=8.0, M_max=(0.1, 0.1, 0.05))
    limited = hl.supervised_controller(law.primary, law.recovery, limits=limits, max_tilt=45.0)
    near = limited.capture(0.0, _swung(0.2))
    assert not near.accepted and "leaves a limit" in near.why and "M_max[1]" in near.why, near.why
    assert near.metrics["max_abs_moment"][1] > limits.M_max[1]
    assert limited.capture(0.0, _swung(0.5)).accepted
    # from eq. (18) the robust law's y chain integrates from the start: 0.10 N m of M1 at 0.3 s
    # (flown at 200 Hz: 0.155 N m), beyond these limits
    assert "|M1| [N m] above M_max[0]" in limited.capture(0.0, hl.paper_initial_state()).why
    # a fast start whose transient under the primary (integrating from its reset: the augmented
    # chains) tilts the thrust into the horizontal plane
    x = reference_state(REF, 0.0)
    x[10:13] += (0.0, 4.0, 0.0)
    fast = law.capture(0.0, x)
    assert not fast.accepted and "meets R33" in fast.why, fast.why


def test_handover_hand_back_hysteresis_and_resets(model):
    primary = hl.robust_controller(model, REF, rate=100.0)
    resets = []
    primary_reset = primary.reset
    primary.reset = lambda: (resets.append(1), primary_reset())[1]
    law = hl.supervised_controller(primary, hl.HoverLQR(model, REF, feedforward=True), dwell=0.1,
                                   check_interval=0.05)
    law.reset()
    n0 = len(resets)
    x_ref = reference_state(REF, 0.0)
    u = law.control_unchecked(0.0, x_ref)
    assert law.state["mode"] == PRIMARY and len(resets) == n0 + 1  # the handover resets the primary
    primary_fresh = hl.robust_controller(model, REF, rate=100.0)
    np.testing.assert_array_equal(u, primary_fresh.control_unchecked(0.0, x_ref))
    # the drone pitched 86 deg (R(3,3) = 0.07 < exit_margin = 0.1): the recovery law flies at once
    x_bad = reference_state(REF, 0.01)
    x_bad[0:4] = rot_to_quat(np.array([[math.cos(1.5), 0, math.sin(1.5)], [0, 1, 0],
                                       [-math.sin(1.5), 0, math.cos(1.5)]]))
    u_bad = law.control_unchecked(0.01, x_bad)
    assert law.state["mode"] == RECOVERY
    np.testing.assert_array_equal(u_bad, law.recovery.control_unchecked(0.01, x_bad))
    why = law.modes[-1].why
    assert why.endswith("(exit_margin = 0.1)") and "exit floor" in why, why  # the lowest condition named
    # hysteresis: within dwell the capture test is not even tried, on the reference itself
    checks = law.state["capture_checks"]
    for t in (0.02, 0.05, 0.1):
        law.control_unchecked(t, reference_state(REF, t))
        assert law.state["mode"] == RECOVERY
    assert law.state["capture_checks"] == checks
    law.control_unchecked(0.11, reference_state(REF, 0.11))  # dwell and check_interval passed
    assert law.state["mode"] == PRIMARY and len(resets) == n0 + 2
    assert [m.mode for m in law.modes] == [PRIMARY, RECOVERY, PRIMARY]
    assert list(law.mode_at([0.0, 0.005, 0.01, 0.1, 0.2])) == [PRIMARY, PRIMARY, RECOVERY, RECOVERY, PRIMARY]
    with pytest.raises(InvalidInputError, match="increasing control instants"):
        law.control_unchecked(0.11, x_ref)
    law.reset()
    assert law.modes == () and law.state["mode"] is None and law.state["capture_checks"] == 0
    assert not np.any(law.primary.state["z"]) and law.primary.state["t"] is None


def test_floors_follow_a_fast_reference(model):
    """The floors are the margin, or half of what the reference itself comes to: the saddle at
    T = 6.2 (above the critical 5.947 s) needs 0.28 of the hover thrust somewhere."""
    ref = hl.Saddle(6.2)
    law = hl.supervised_controller(hl.robust_controller(model, ref, rate=100.0), hl.HoverLQR(model, ref, feedforward=True))
    floors = law.floors
    assert floors["R33"] == pytest.approx((0.2, 0.1))  # R(3,3) stays above 0.4 along it: the margin
    f_capture, f_exit = floors["f/(m g)"]
    assert 0.1 < f_capture < 0.2 and f_exit == pytest.approx(f_capture / 2)
    assert law.capture(0.0, reference_state(ref, 0.0)).accepted
    with pytest.raises(InvalidInputError, match="the reference is singular|the reference itself meets"):
        hl.supervised_controller(hl.robust_controller(model, hl.Saddle(5.0), rate=100.0),
                                 hl.HoverLQR(model, hl.Saddle(5.0), feedforward=True))


def test_monitors_are_the_active_laws(law):
    specs = law.monitor_specs()
    assert specs == law.primary.monitor_specs()  # the hover LQR has none
    law.reset()
    x = _swung(1.2)
    law.control_unchecked(0.0, x)
    assert law.state["mode"] == RECOVERY
    idle = law.monitor_values(0.0, x, law.evaluate_fast(0.0, x))
    x_ref = reference_state(REF, 0.0)
    assert len(idle) == len(specs) and all(v > 0 for v in idle)
    np.testing.assert_allclose(idle, law.primary.monitor_values(0.0, x_ref, law.primary.evaluate_fast(0.0, x_ref)))
    law.reset()
    law.control_unchecked(0.0, x_ref)
    assert law.state["mode"] == PRIMARY
    d = law.evaluate_fast(0.0, x_ref)
    assert law.monitor_values(0.0, x_ref, d) == law.primary.monitor_values(0.0, x_ref, law.primary.evaluate_fast(0.0, x_ref))


def test_accepted_start_is_the_primary_exactly(model):
    x0 = hl.paper_initial_state()
    robust = hl.robust_controller(model, REF, rate=100.0)
    sup = hl.supervised_controller(hl.robust_controller(model, REF, rate=100.0), hl.HoverLQR(model, REF, feedforward=True))
    a = hl.fly(model, robust, x0, 3.0, control_rate=100)
    b = hl.fly(model, sup, x0, 3.0, control_rate=100)
    assert a.status == b.status == hl.Status.COMPLETED
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.u, b.u)
    assert [m.mode for m in sup.modes] == [PRIMARY] and sup.modes[0].t == 0.0


def test_a_1_2_rad_swing_is_captured():
    kind, what, value, ok, status = _robust_run(("supervised", "swing_rad", 1.2, 14.0, 7.0, {}))
    assert ok and status == "completed"
    assert not _robust_run(("robust", "swing_rad", 1.2, 14.0, 7.0, {}))[3]  # the primary alone does not


def test_the_capture_run_flies_recovery_then_primary(model):
    law = make_controller("supervised", model, REF, rate=200.0)
    res = hl.fly(model, law, _swung(1.2), 4.0, control_rate=200)
    assert res.status == hl.Status.COMPLETED
    modes = law.modes
    assert [m.mode for m in modes] == [RECOVERY, PRIMARY]
    assert "swing 1.200 rad > 1 rad (capture_swing" in modes[0].why
    assert 0.0 < modes[1].t < 2.0  # measured: 0.3 s
    flown = law.mode_at(res.t)
    assert flown[0] == RECOVERY and flown[-1] == PRIMARY
    # the primary's state starts at its handover (reset there): its integrals are of 3.25 s at most
    assert law.state["primary"]["t"] == pytest.approx(res.t[-2])


def test_the_closed_form_at_the_handover_is_the_primarys_flight(model):
    """The capture test's prediction is the robust law's flight after the handover: its
    conditional integration (augmented chains from z = 0, switched at the window) and its own
    chain state (layer 2's entries read layer 1's law) in the closed form."""
    law = make_controller("supervised", model, REF, rate=200.0)
    res = hl.fly(model, law, _swung(1.2), 3.0, control_rate=200)
    t_h = law.modes[1].t
    k = int(np.searchsorted(res.t, t_h - 1e-9))
    xk = model.project(res.x[k])
    law.primary.reset()
    aug, win = law._aug
    a = analytic_solution(law._base, xk, res.t[k:], t0=float(res.t[k]), augmented=aug, integral_window=win,
                          xi0=law.primary.chain_state(res.t[k], xk))
    assert np.abs(res.x[k:] - a.x).max() < 0.02  # measured 6.4e-3 (200 Hz sample-and-hold)
    np.testing.assert_allclose(np.abs(res.u[k:, 1:]).max(axis=0), np.abs(a.u[:, 1:]).max(axis=0), rtol=0.02)
    # without the law's own chain state (the paper law's, F1's thrust derivatives) it is not
    b = analytic_solution(law._base, xk, res.t[k:], t0=float(res.t[k]), augmented=aug, integral_window=win)
    assert np.abs(res.x[k:] - b.x).max() > 0.1
    with pytest.raises(InvalidInputError, match=r"xi0 must be 4 finite chain states of lengths \[2, 6, 6, 2\]"):
        analytic_solution(law._base, xk, res.t[k:], t0=float(res.t[k]), xi0=[np.zeros(2)] * 4)
    with pytest.raises(InvalidInputError, match=r"augmented\[1\] must be the \(7, 7\) matrix"):
        analytic_solution(law._base, xk, res.t[k:], t0=float(res.t[k]), augmented=(None, np.eye(3), None, None))
    with pytest.raises(InvalidInputError, match="integral_window must be 4 positive numbers"):
        analytic_solution(law._base, xk, res.t[k:], t0=float(res.t[k]), augmented=aug, integral_window=(0.25, 0.25))


def test_simulate_reads_the_control_rate_from_the_law(law, model):
    assert law.sampling.rate == 100.0 and law.sampling.stateful
    a = hl.simulate(model, law, hl.paper_initial_state(), 0.1)
    b = hl.fly(model, law, hl.paper_initial_state(), 0.1, control_rate=100)
    assert a.settings["control_rate_hz"] == 100.0
    np.testing.assert_array_equal(a.x, b.x)
    with pytest.raises(InvalidInputError, match="control_rate = 200 Hz: pass control_rate=100"):
        hl.fly(model, law, hl.paper_initial_state(), 1.0, control_rate=200)


def test_bad_inputs(model):
    rob = hl.robust_controller(model, REF, rate=100.0)
    lqr = hl.HoverLQR(model, REF, feedforward=True)
    with pytest.raises(InvalidInputError, match="primary must be a hierarchical law.*got HoverLQR"):
        hl.supervised_controller(lqr, lqr)
    with pytest.raises(InvalidInputError, match="recovery must track the primary's reference"):
        hl.supervised_controller(rob, hl.HoverLQR(model, hl.Saddle(8.0), feedforward=True))
    with pytest.raises(InvalidInputError, match="recovery must be a controller"):
        hl.supervised_controller(rob, "hover-lqr-ff")
    for kw, match in [({"margin": 1.0}, r"margin must be in \(0, 1\).*got margin = 1.0"),
                      ({"margin": 0.2, "exit_margin": 0.3}, r"exit_margin must be in \(0, margin = 0.2\)"),
                      ({"capture_swing": 2.0}, r"capture_swing must be an angle in rad in \(0, pi/2\)"),
                      ({"n_samples": 5}, "n_samples must be an integer >= 10; got n_samples = 5"),
                      ({"dwell": -1.0}, "dwell must be a nonnegative number of s; got dwell = -1.0"),
                      ({"horizon": 0.0}, "horizon must be a positive finite number; got horizon = 0.0"),
                      ({"check_interval": math.inf}, "check_interval must be a positive finite number"),
                      ({"max_tilt": 200}, r"max_tilt must be a number of degrees in \(0, 180\]"),
                      ({"limits": (8.0, 0.1)}, "limits must be an ActuatorLimits"),
                      ({"limits": hl.sim.conditions.ActuatorLimits(f_max=3.5)},
                       "the capture test refuses the reference's own state at t = 0.*f_max")]:
        with pytest.raises(InvalidInputError, match=match):
            hl.supervised_controller(rob, lqr, **kw)
    with pytest.raises(InvalidInputError, match="primary must be one of"):
        make_controller("supervised", model, REF, rate=100.0, primary="geometric")
    with pytest.raises(InvalidInputError, match="recovery must be one of"):
        make_controller("supervised", model, REF, rate=100.0, recovery="supervised")
    with pytest.raises(InvalidInputError, match=r"primary = 'hierarchical' passes the options.*got also \['integral'\]"):
        make_controller("supervised", model, REF, rate=100.0, primary="hierarchical", integral=False)
    with pytest.raises(InvalidInputError, match="'supervised' needs rate"):
        make_controller("supervised", model, REF)


def test_a_batch_flies_in_c_where_the_primary_flies_throughout_and_is_the_single_flight(model):
    """simulate_batch flies the supervised law's flights in C where its capture test accepts the
    start (the primary's C with the hand-back test after each step) and in the Python loop where
    it does not; a flight that hands back mid-flight is flown again from its start by the
    Python loop. Each flight is the single flight (the Python loop's) bit for bit."""
    law = make_controller("supervised", model, REF, rate=100.0)
    assert law.flight_kernel().batch_only and law.flight_kernel().hand_back is not None
    x_ref = reference_state(REF, 0.0)
    X0 = np.stack([x_ref, _swung(0.8), _swung(1.2)])   # the last: the capture test refuses it
    params = [model.params, hl.QuadLoadParams(m_L=0.2), model.params]   # the second hands back at 3.72 s
    s = hl.SampleAndHold(100.0)
    batch = hl.simulate_batch(law, X0, 4.0, s, params=params, trajectories=True)
    assert batch.settings["engine"] == "mixed" and batch.settings["n_compiled"] == 2
    switched = []
    for i in range(3):
        one = hl.simulate(hl.QuadLoad(params[i]), law, X0[i], 4.0, sampling=s)
        assert batch.status[i] is one.status and batch.message[i] == one.message
        np.testing.assert_array_equal(batch.trajectories[i][1], one.x)
        np.testing.assert_array_equal(batch.trajectories[i][2], one.u)
        switched.append([m.mode for m in law.modes])
    assert switched == [[PRIMARY], [PRIMARY, RECOVERY, PRIMARY], [RECOVERY, PRIMARY]]


def test_a_batch_leaves_the_law_as_it_found_it_and_flies_what_c_cannot_in_python(model):
    """The supervised law declares snapshot()/restore(): a batch puts its state back, whichever
    engine flew which flight; a condition the compiled flight cannot fly (a random force held
    for 10 µs over 2 s) sends the flight to the Python loop instead of refusing the batch."""
    law = make_controller("supervised", model, REF, rate=100.0)
    hl.simulate(model, law, _swung(1.2), 1.0, sampling=hl.SampleAndHold(100.0))
    before = [m.mode for m in law.modes]
    assert before == [RECOVERY, PRIMARY]
    x_ref = reference_state(REF, 0.0)
    batch = hl.simulate_batch(law, np.stack([_swung(1.2), x_ref]), 1.0, hl.SampleAndHold(100.0))
    assert batch.settings["n_compiled"] == 1 and [m.mode for m in law.modes] == before
    s = hl.SampleAndHold(100.0, disturbance=hl.Disturbance(random_load=0.1, random_hold=1e-5, seed=3))
    batch = hl.simulate_batch(law, x_ref, 2.0, s, trajectories=True)   # 2e5 rows of forces: beyond the C's table
    one = hl.simulate(model, law, x_ref, 2.0, sampling=s)
    assert batch.settings["engine"] == "python" and batch.status == (one.status,)
    np.testing.assert_array_equal(batch.trajectories[0][1], one.x)
