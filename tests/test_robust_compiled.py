"""The robust law flown by its exported C (``robust_controller(..., backend="auto")``, the
default: hierlin.codegen.robust_kernel) against the same law stepped in Python
(``backend="python"``, the reference), in every loop that flies it.

Tolerance. The C is the export that tests/test_robust_c99.py checks against the Python step on
replayed measurements (3e-14 of |u| per step: the same operations, in another order where NumPy
and LAPACK choose theirs). Here the two fly closed loops, so a difference of one instant is fed
back through the plant, the filter, the integrals and the estimate (which divides the chain
differences by up to T^5 = 1e-10 s^5) into every later instant. The loops are stable and so the
differences stay at rounding: measured over the runs below, at most 3e-13 of |u| at an instant
and 5e-12 in a state entry (the mismatched plant with noise, delay, limits and the estimate;
2e-14 and 9e-14 on the nominal 21 s saddle). The assertions allow 1e-9 of |u| and 1e-9 in the
state (m, m/s, rad, rad/s), three orders above what is measured and far below anything a flight
can show (the tracking targets are millimetres).
"""
import dataclasses
import math
import warnings

import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen.build import KernelBuildError, compiler
from hierlin.errors import InvalidInputError
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from conftest import tilted
from tolerances import LAW_ROUNDOFF, robust_step_roundoff

pytestmark = pytest.mark.skipif(compiler() is None, reason="needs a C compiler (the robust law's kernel too)")

#: The C step's inputs against the Python step's, relative to max(1, |u|): the longest flight here
#: (15 s at 200 Hz) in tolerances.robust_step_roundoff.
RTOL_U = robust_step_roundoff(3000)
#: The flights' states: the inputs' difference carried by the held plant (at most T / m of it a
#: period, which the closed loop contracts), at the largest input (10 N): RTOL_U at scale 10.
ATOL_X = robust_step_roundoff(3000, scale=10.0)
MODEL = hl.QuadLoad()
SADDLE = hl.Saddle(7.0)
_P0 = MODEL.params
_J = np.asarray(_P0.J_B)
_J = np.diag(_J) if _J.ndim == 2 else _J
MISMATCHED = hl.QuadLoad(dataclasses.replace(_P0, m_L=1.3 * _P0.m_L, l=1.1 * _P0.l, J_B=tuple(1.2 * _J)))
HEAVY = hl.QuadLoad(hl.QuadLoadParams(m_L=0.13))
NOISE = MeasurementNoise(position=5e-4, attitude=2e-4, seed=3)
LIMITS = ActuatorLimits(f_max=6.0, M_max=(0.1, 0.1, 0.05))

#: (plant, reference, law options, start, t_end, simulate's conditions)
RUNS = {
    "nominal saddle": (MODEL, SADDLE, {}, hl.paper_initial_state(), 21.0, {}),
    "mismatch, noise, delay, limits, estimate": (
        MISMATCHED, SADDLE, dict(observer_bandwidth=20.0, delay=0.02, limits=LIMITS), hl.paper_initial_state(), 7.0,
        dict(noise=NOISE, delay=0.02, limits=LIMITS,
             disturbance=Disturbance(load=(0.03, 0.0, -0.04), drone=(0.06, 0.08, 0.0)))),
    "wind setting: the estimate at 120 rad/s, mismatch, noise, delay": (
        MISMATCHED, SADDLE, dict(observer_bandwidth=120.0, delay=0.02), hl.paper_initial_state(), 7.0,
        dict(noise=NOISE, delay=0.02, disturbance=Disturbance(load=(0.03, 0.0, -0.04), drone=(0.06, 0.08, 0.0)))),
    "hover with a push": (MODEL, hl.Hover(), {}, hl.hover_state([0.0, 0.0, 0.0]), 10.0,
                          dict(disturbance=Disturbance(load=(0.05, 0.0, 0.0)))),
}
#: tests/test_robust_c99.py's option sets (each branch of the C on and off), on its flight
C99_OPTIONS = {
    "estimate+delay": dict(observer_bandwidth=20.0, delay=0.02),
    "raw, no average": dict(average=False, measurement_filter=None, delay=0.01),
    "limits, ESO, no integral": dict(observer_bandwidth=20.0, correct=False, integral=False,
                                     limits=ActuatorLimits(f_max=4.0, M_max=(0.05, 0.05, 0.02))),
    "window 3, raw rates": dict(observer_bandwidth=20.0, observer_window=3, correction_bandwidth=math.inf,
                                gains="paper", substeps=6),
}
for _key, _opts in C99_OPTIONS.items():
    RUNS[_key] = (HEAVY, SADDLE, _opts, hl.paper_initial_state(), 7.0,
                  dict(noise=NOISE, delay=_opts.get("delay", 0.0), limits=_opts.get("limits")))


def _laws(ref=SADDLE, **opts):
    py = hl.robust_controller(MODEL, ref, 100.0, backend="python", **opts)
    c = hl.robust_controller(MODEL, ref, 100.0, **opts)
    assert (py.backend, c.backend) == ("python", "compiled")
    return py, c


def _same_u(a, b):
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    assert a.shape == b.shape
    scale = np.maximum(np.linalg.norm(a, axis=1), 1e-300)
    worst = float(np.max(np.linalg.norm(a - b, axis=1) / scale))
    assert worst <= RTOL_U, worst


def _same_state(a, b):
    assert a["t"] == b["t"]
    np.testing.assert_array_equal(a["integrating"], b["integrating"])
    for k in ("z", "d_hat", "c_hat", "x_filtered"):
        if a[k] is None:
            assert b[k] is None
            continue
        want = np.asarray(a[k])
        np.testing.assert_allclose(b[k], want, rtol=0, atol=RTOL_U * max(1.0, float(np.abs(want).max())), err_msg=k)


def _same_result(rp, rc):
    assert rc.status is rp.status and rc.message == rp.message and rc.t_final == rp.t_final
    np.testing.assert_array_equal(rc.t, rp.t)
    np.testing.assert_allclose(rc.x, rp.x, rtol=0, atol=ATOL_X)
    _same_u(rp.u, rc.u)


@pytest.mark.parametrize("key", list(RUNS))
def test_c_backed_law_flies_as_the_python_law(key):
    """The same flight (status, message, every state and input to the module's tolerance) and the
    same state at its end, for every option set, plant mismatch and condition of the loop."""
    plant, ref, opts, x0, t_end, cond = RUNS[key]
    py, c = _laws(ref, **opts)
    rp = hl.fly(plant, py, x0, t_end, control_rate=100, **cond)
    rc = hl.fly(plant, c, x0, t_end, control_rate=100, **cond)
    assert rp.ok, rp.message
    _same_result(rp, rc)
    _same_state(py.state, c.state)
    if py.design.integral:
        assert np.any(np.abs(c.state["z"]) > 1e-6)   # the integral took part
    if py.design.observer_bandwidth is not None:
        assert np.any(np.abs(c.state["d_hat"]) > 1e-2)   # and the estimate


def _measurements(n=60):
    """(t, x) of the first n instants of the Python law's flight on the heavy plant with noise."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, backend="python", observer_bandwidth=20.0, delay=0.02)
    rec, plain = [], law.control_unchecked

    def recording(t, x):
        rec.append((t, np.array(x, dtype=float)))
        return plain(t, x)

    law.control_unchecked = recording
    hl.fly(HEAVY, law, hl.paper_initial_state(), n / 100.0, control_rate=100, noise=NOISE, delay=0.02)
    return rec[:n]


def test_state_reset_time_order_and_gaps_are_the_python_laws():
    """Step for step the same u and state; an instant repeated or earlier raises the Python
    law's InvalidInputError (same message) and changes nothing; reset() repeats the run bit for
    bit; a skipped instant restarts the histories (the gap counted) in both."""
    py, c = _laws(observer_bandwidth=20.0, delay=0.02)
    rec = _measurements()
    assert c.state.keys() == py.state.keys() == {"z", "integrating", "d_hat", "c_hat", "t", "x_filtered"}
    _same_state(py.state, c.state)
    assert c.state["t"] is None and c.state["x_filtered"] is None
    first = []
    for t, x in rec[:40]:
        u = py.control_unchecked(t, x)
        first.append(c.control_unchecked(t, x))
        _same_u(u, first[-1])
        _same_state(py.state, c.state)
    for t_bad in (rec[39][0], rec[10][0]):
        msgs = []
        for law in (py, c):
            before = law._full_state()
            with pytest.raises(InvalidInputError, match="increasing control instants") as err:
                law.control_unchecked(t_bad, rec[40][1])
            msgs.append(str(err.value))
            after = law._full_state()
            assert after["t_prev"] == before["t_prev"] and after["n"] == before["n"]
        assert msgs[0] == msgs[1]
    for t, x in rec[40:50]:   # the run goes on as if the bad calls had not been made
        _same_u(py.control_unchecked(t, x), c.control_unchecked(t, x))
    for t, x in rec[51:]:     # one instant skipped: a gap
        _same_u(py.control_unchecked(t, x), c.control_unchecked(t, x))
    fp, fc = py._full_state(), c._full_state()
    assert fp["gaps"] == fc["gaps"] == 1 and len(fp["meas"]) == len(fc["meas"]) and fp["n"] == fc["n"]
    c.reset()
    assert c.state["t"] is None and not np.any(c.state["z"])
    again = [c.control_unchecked(t, x) for t, x in rec[:40]]
    np.testing.assert_array_equal(np.array(again), np.array(first))


@pytest.mark.parametrize("x", [tilted([1.0, 0, 0, 0], [1.0, 0, 0]),            # beta1 = 0
                               tilted([0.5, 0.5, 0.5, 0.5], [0.3, 0.0, -1.0])])  # R33 = 0
def test_singular_state_raises_the_python_laws_error(x):
    """At a singular state the C refuses and the Python step, from the C's state, raises the
    SingularStateError the Python law raises (same which, value, t, message); evaluate_fast too."""
    errors = []
    for law in _laws(observer_bandwidth=20.0):
        law.reset()
        with pytest.raises(hl.SingularStateError) as step:
            law.control_unchecked(0.0, x)
        with pytest.raises(hl.SingularStateError) as fast:
            law.evaluate_fast(0.0, x)
        errors.append([(e.value.which, e.value.value, e.value.t, str(e.value)) for e in (step, fast)])
    assert errors[0] == errors[1]


def test_a_refusal_mid_run_leaves_the_python_laws_state():
    """A singular measurement after 30 instants of a run with the estimate: the same error, and
    the C-backed law's state afterwards is the Python law's (the Python step's, written back)."""
    py, c = _laws(observer_bandwidth=20.0, measurement_filter=None)   # the raw measurement reaches the kernel
    rec = _measurements(31)
    for t, x in rec[:30]:
        py.control_unchecked(t, x)
        c.control_unchecked(t, x)
    bad = tilted([1.0, 0, 0, 0], [1.0, 0, 0])
    errors = []
    for law in (py, c):
        with pytest.raises(hl.SingularStateError) as err:
            law.control_unchecked(rec[30][0], bad)
        errors.append((err.value.which, err.value.t, str(err.value)))
    assert errors[0] == errors[1]
    fp, fc = py._full_state(), c._full_state()
    assert fp.keys() == fc.keys()
    for k in fp:
        if k in ("meas", "inputs"):
            assert len(fp[k]) == len(fc[k]), k
            for a, b in zip(fp[k], fc[k]):
                assert a[0] == b[0]
                for va, vb in zip(a[1:], b[1:]):
                    np.testing.assert_allclose(vb, va, rtol=0, atol=RTOL_U * max(1.0, float(np.abs(va).max())))
        elif isinstance(fp[k], np.ndarray):
            np.testing.assert_allclose(fc[k], fp[k], rtol=0, atol=RTOL_U * max(1.0, float(np.abs(fp[k]).max())),
                                       err_msg=k)
        else:
            assert fc[k] == fp[k], k


def test_a_flight_into_a_singular_condition_ends_the_same():
    """The T = 5 saddle meets det beta2 = 0 at 2.01 s (tests/test_robust.py): the monitors of
    the C-backed law (evaluate_fast at every instant) end the flight with the same status,
    message and time."""
    ref = hl.Saddle(5.0)
    py = hl.robust_controller(MODEL, ref, 200.0, gains="paper", integral=False, average=False, backend="python")
    c = hl.robust_controller(MODEL, ref, 200.0, gains="paper", integral=False, average=False)
    rp = hl.fly(MODEL, py, hl.paper_initial_state(), 15.0, control_rate=200)
    rc = hl.fly(MODEL, c, hl.paper_initial_state(), 15.0, control_rate=200)
    assert rp.status is hl.Status.SINGULAR_DECOUPLING and "det beta2" in rp.message
    _same_result(rp, rc)


def test_monitors_read_the_present_state():
    """evaluate_fast and monitor_values at a state of the run, with each law's present state
    (integrating, with an estimate): the same u, determinants, chain inputs and monitors, and
    neither advances the law."""
    py, c = _laws(observer_bandwidth=20.0, delay=0.02)
    rec = _measurements()
    for t, x in rec:
        py.control_unchecked(t, x)
        c.control_unchecked(t, x)
    assert np.any(c.state["integrating"]) and np.any(c.state["d_hat"])
    before = c._full_state()
    t, x = rec[-1][0] + 0.01, rec[-1][1]
    dp, dc = py.evaluate_fast(t, x), c.evaluate_fast(t, x)
    assert dc.t == dp.t
    _same_u(dp.u, dc.u)
    _same_u(dp.v, dc.v)
    np.testing.assert_allclose(dc.dets, dp.dets, rtol=RTOL_U)
    # each monitor to RTOL_U of its size, and one near zero to the law's rounding at the unit scale
    np.testing.assert_allclose(c.monitor_values(t, x, dc), py.monitor_values(t, x, dp), rtol=RTOL_U, atol=LAW_ROUNDOFF)
    after = c._full_state()
    assert after["t_prev"] == before["t_prev"] and np.array_equal(after["z"], before["z"])


def test_backend_choice_and_fallbacks(tmp_path, monkeypatch):
    """The default steps in C, "python" in Python; a law with no C form (a model that is not
    the QuadLoad, a reference without one) steps in Python without a word, or raises with
    "compiled"; a compiler that
    fails gives one RuntimeWarning and the Python step, or the KernelBuildError with "compiled"."""
    assert hl.robust_controller(MODEL, SADDLE, 100.0).backend == "compiled"
    assert hl.robust_controller(MODEL, SADDLE, 100.0, backend="compiled").backend == "compiled"
    assert hl.robust_controller(MODEL, SADDLE, 100.0, backend="python").backend == "python"

    class OwnQuadLoad(hl.QuadLoad):
        pass

    class NoCSaddle(hl.Saddle):
        def c_form(self):
            return None

    own = OwnQuadLoad()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert hl.robust_controller(own, SADDLE, 100.0).backend == "python"
        assert hl.robust_controller(MODEL, NoCSaddle(7.0), 100.0).backend == "python"
    with pytest.raises(InvalidInputError, match="quad-load's C"):
        hl.robust_controller(own, SADDLE, 100.0, backend="compiled")
    with pytest.raises(InvalidInputError, match="has no C form"):
        hl.robust_controller(MODEL, NoCSaddle(7.0), 100.0, backend="compiled")

    # a shape of the law no other test builds (13 periods of delay: its rings), so that its step
    # is compiled here (the laws of one shape share a build; numbers alone would not do)
    unique = dict(delay=0.13)
    hl.robust_controller(MODEL, SADDLE, 100.0, backend="python", **unique)  # the paper law's kernel is cached
    fake = tmp_path / "failing-cc"
    fake.write_text("#!/bin/sh\necho 'fake compiler: no' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    with pytest.warns(RuntimeWarning, match="(?s)robust law.s compiled step is unavailable.*fake compiler: no"):
        law = hl.robust_controller(MODEL, SADDLE, 100.0, **unique)
    assert law.backend == "python"
    res = hl.fly(MODEL, law, hl.paper_initial_state(), 0.5, control_rate=100)
    assert res.ok
    with pytest.raises(KernelBuildError, match="fake compiler: no"):
        hl.robust_controller(MODEL, SADDLE, 100.0, backend="compiled", **unique)


def test_mujoco_flies_the_c_backed_law():
    """plant="mujoco" with the robust law: the C-backed flight is the Python-backed one."""
    pytest.importorskip("mujoco")
    py, c = _laws()
    rp = hl.fly(MODEL, py, hl.paper_initial_state(), 2.0, plant="mujoco", control_rate=100)
    rc = hl.fly(MODEL, c, hl.paper_initial_state(), 2.0, plant="mujoco", control_rate=100)
    assert rp.ok and rp.settings["plant"] == "mujoco"
    _same_result(rp, rc)


def test_monte_carlo_picks_the_c_backed_law():
    """controller="robust" in the Monte Carlo study builds the C-backed law, and its rows are
    those of the Python-backed law (controller_options backend="python")."""
    import dataclasses as dc

    from hierlin.studies.montecarlo import MonteCarloSpec, _controller, run_samples

    spec = MonteCarloSpec(controller="robust", t_end=1.0, rate=100.0, settle=0.5, noise_position=0.002)
    assert _controller("robust", spec.period, spec.rate)[2].backend == "compiled"
    rows_c = run_samples(dc.asdict(spec), [0, 1], 3)
    rows_p = run_samples(dc.asdict(dc.replace(spec, controller_options={"backend": "python"})), [0, 1], 3)
    assert [r["status"] for r in rows_c] == [r["status"] for r in rows_p] == ["completed", "completed"]
    for a, b in zip(rows_c, rows_p):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float):
                # the sample's draws (equal), t_final (equal) and the load's position error, a norm of 3
                # state entries of two flights that agree to ATOL_X each: sqrt(3) ATOL_X
                assert a[k] == pytest.approx(b[k], rel=RTOL_U, abs=math.sqrt(3) * ATOL_X), k
            else:
                assert a[k] == b[k], k


def test_gym_residual_mode_flies_the_c_backed_law():
    """QuadLoadEnv(mode="residual", controller="robust") steps the C-backed law: with a zero
    residual it is the Python-backed law's episode."""
    pytest.importorskip("gymnasium")
    from hierlin.envs import QuadLoadEnv

    envs = [QuadLoadEnv(mode="residual", controller="robust", t_end=1.0),
            QuadLoadEnv(mode="residual", t_end=1.0,
                        controller=hl.robust_controller(MODEL, SADDLE, 100.0, backend="python"))]
    assert [e.controller.backend for e in envs] == ["compiled", "python"]
    runs = []
    for env in envs:
        env.reset(seed=5)
        obs, rewards, us, tensions = [], [], [], []
        for _ in range(100):
            o, r, term, trunc, info = env.step(np.zeros(4))
            obs.append(o)
            rewards.append(r)
            us.append(info["u"])
            tensions.append(info["tension"])
        assert trunc and not term
        runs.append((np.array(obs), np.array(rewards), np.array(us), np.array(tensions)))
    (oc, rc, uc, Tc), (op, rp, up, Tp) = runs
    _same_u(up, uc)
    # the observation: the states, the reference (the same) and state - reference: the flights' ATOL_X
    np.testing.assert_allclose(oc, op, rtol=0, atol=ATOL_X)
    # the tension T = (m_L / m) (-f (p, R e3) + m_B l |omega|^2): f moves by RTOL_U |u|, (p, R e3) by at most
    # |dp| + |d(R e3)| <= sqrt(3) ATOL_X + 4 |dq| <= 10 ATOL_X, |omega|^2 by 2 |omega| sqrt(3) ATOL_X
    P = MODEL.params
    omega = np.linalg.norm(op[:, 16:19], axis=1)
    tension_tol = P.m_L / P.m_total * (RTOL_U * np.linalg.norm(up, axis=1) + 10 * ATOL_X * np.abs(up[:, 0])
                                       + P.m_B * P.l * 2 * omega * math.sqrt(3) * ATOL_X)
    assert np.all(np.abs(Tc - Tp) <= tension_tol)
    # the reward -(w_p |e_p|^2 + w_v |e_v|^2 + w_e |du|^2 + w_T s^2), s the shortfall max(0, floor - T) / floor:
    # with a zero residual the input is the law's inside the limits (du = 0 exactly in both); a square a^2
    # with a moved by at most da moves by at most (2 |a| + da) da: |de| <= sqrt(3) ATOL_X for e_p and e_v
    # (3 entries each), ds <= tension_tol / floor
    core = envs[1]._core
    for U in (up, uc):
        assert np.all((U > core.u_low) & (U < core.u_high))
    W = core.reward
    de = math.sqrt(3) * ATOL_X
    ds = tension_tol / core.t_floor
    short = np.maximum(0.0, core.t_floor - Tp) / core.t_floor
    reward_tol = (W.position * (2 * np.linalg.norm(op[:, 25:28], axis=1) + de) * de
                  + W.velocity * (2 * np.linalg.norm(op[:, 28:31], axis=1) + de) * de
                  + W.tension * (2 * short + ds) * ds)
    assert np.all(np.abs(rc - rp) <= reward_tol)
