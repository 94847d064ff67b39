"""The robust law (hierlin.control.robust): the augmented gains in closed form, the reference-shift
realization against the generated Python with the virtual inputs replaced, the continuous law's
closed loop against the augmented linear system, the sampled-data law's estimates at zero without
mismatch, the targets it meets, and bad input."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import hierlin as hl
from hierlin.control.robust import INTEGRAL_POLE_FACTOR, _DEGREE, _OFFSET, augmented_matrix
from hierlin.engine.gains import closed_loop_matrix
from hierlin.errors import InvalidInputError
from hierlin.references.base import reference_jet
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.studies.factories import make_controller
from tolerances import FEW_OPS, LAW_CONDITION, law_roundoff, ode_bound, roundoff, run_roundoff

MODEL = hl.QuadLoad()
SADDLE = hl.Saddle(period=7.0)


@pytest.fixture(scope="module")
def robust():
    return hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0)


def test_integral_gains_closed_form():
    # (s + 1)^3 = s^3 + 3 s^2 + 3 s + 1 -> v = -z - 3 h - 3 h'
    np.testing.assert_allclose(hl.integral_gains([-1.0, -2.0], pole=-1.0), [-1.0, -3.0, -3.0])
    F = np.array([-1.0, -1.7320508075688772])
    K = hl.integral_gains(F)  # the added pole: INTEGRAL_POLE_FACTOR times the slowest real part
    # the augmented poles: those of the chain (s^2 + sqrt(3) s + 1) and the added one
    want = np.polymul([1.0, math.sqrt(3), 1.0], [1.0, INTEGRAL_POLE_FACTOR * math.sqrt(3) / 2])
    # the 3x3 eigenproblem (27 operations, backward stable) moves the roots by roundoff(27) |A| cond(V)
    # (Bauer-Fike; cond(V) = 18); a coefficient e_k of the roots moves by at most sum_i e_(k-1) of the
    # others, <= 3 max(1, 2 rho, rho^2) per unit of a root (rho the largest |root|): 1.2e-11 here
    A = augmented_matrix(K)
    lam, V = np.linalg.eig(A)
    rho = np.abs(lam).max()
    tol = roundoff(27, condition=np.linalg.cond(V)) * np.linalg.norm(A, 2) * 3 * max(1.0, 2 * rho, rho ** 2)
    np.testing.assert_allclose(np.real(np.poly(np.linalg.eigvals(A))), want, atol=tol)
    with pytest.raises(InvalidInputError, match="does not stabilize"):
        hl.integral_gains([1.0, -1.0])
    with pytest.raises(InvalidInputError, match="pole must be a negative"):
        hl.integral_gains(F, pole=0.5)


def _law_with_virtual_inputs(ctrl, t, x, v, v1_jet):
    """The paper's law from the generated Python (not the kernel) with the virtual inputs v (4,)
    and the jet of v1 given: the independent side of the shift test."""
    ref = reference_jet(ctrl.reference, t, ctrl.reference_order).tolist()
    comps = x.tolist()
    vjets = [list(v1_jet), None, None, None]
    u = np.zeros(4)
    for plan in ctrl._plans:
        sig = [ref[k][c] if kind == "ref" else vjets[c][k] for kind, c, k in plan.sources]
        out = plan.fn.scalar(*comps, *sig)
        m = plan.m
        pos = sum(plan.degrees)
        beta = np.array(out[pos:pos + m * m], dtype=float).reshape(m, m)
        b = np.array(out[pos + m * m:pos + m * m + m], dtype=float)
        vv = np.array([v[plan.first_output + j] for j in range(m)])
        u[list(plan.input_indices)] = np.linalg.solve(beta, vv - b)
    return u


def test_shifted_reference_is_the_law_with_other_virtual_inputs(robust):
    rng = np.random.default_rng(3)
    base = robust.controller
    d = robust.design
    for k in range(6):
        x = hl.paper_initial_state() if k == 0 else base.model.project(
            hl.hover_state(rng.normal(size=3)) + 0.05 * rng.normal(size=19))
        t = float(rng.uniform(0, 7))
        z, dhat, c = rng.normal(size=4), rng.normal(size=4), rng.normal(size=16) * 0.1
        on = rng.random(4) < 0.5 if k else np.ones(4, dtype=bool)
        c[list(_OFFSET)] = 0.0
        R = reference_jet(SADDLE, t, 6)
        u = robust._evaluate(t, x[None], R[None], z, on, dhat, c)[0]
        # the robust virtual inputs from their definition: integrating v_i = K_i (z_i, xi_i + c_i),
        # else F_i (xi_i + c_i), minus d_i^; layer 2 reads the jet of v1 + d1^
        xi1 = base.diagnostics(t, x).xi[0] + c[0:2]   # xi1 does not depend on the shifts
        if on[0]:
            zeta = np.concatenate([[z[0]], xi1])
            jet = np.array([d.gains[0] @ np.linalg.matrix_power(augmented_matrix(d.gains[0]), n) @ zeta for n in range(5)])
        else:
            jet = np.array([d.base[0] @ np.linalg.matrix_power(closed_loop_matrix(d.base[0]), n) @ xi1 for n in range(5)])
        refs = robust._layer1(R[None], x[None], z, on, c)[0]
        _, XI = robust._kernel(t, x[None], refs[None], want_xi=True)  # layer 2's xi, with that jet
        v = [jet[0] - dhat[0]]
        for i in (1, 2, 3):
            o, r = _OFFSET[i], _DEGREE[i]
            xt = XI[0, o:o + r] + c[o:o + r]
            vi = d.gains[i][0] * z[i] + d.gains[i][1:] @ xt if on[i] else d.base[i] @ xt
            v.append(vi - dhat[i])
        want = _law_with_virtual_inputs(base, t, x, np.array(v), jet)
        # the law two ways (the robust law's kernel, the generated Python with these virtual inputs, their
        # jets by matrix powers here): LAW_ROUNDOFF of the inputs' scale
        np.testing.assert_allclose(u, want, rtol=0, atol=law_roundoff(want))


def test_continuous_law_is_the_augmented_linear_system():
    # integrating from the start (no window) and the paper's gains: the augmented chains from
    # eq. (18)'s start (the scaled default gains with their integrators leave the regular set)
    robust = hl.robust_controller(MODEL, SADDLE, 100.0, gains="paper", integral_window=math.inf)
    x0 = hl.paper_initial_state()
    s0 = robust.initial_state(0.0, x0)

    def rhs(t, y):
        u, sd = robust.continuous(t, y[:19], y[19:])
        return np.concatenate([MODEL.dynamics_unchecked(y[:19], u), sd])

    sol = scipy.integrate.solve_ivp(rhs, (0.0, 3.0), np.concatenate([x0, s0]), method="DOP853",
                                    rtol=1e-12, atol=1e-12, dense_output=True)
    assert sol.status == 0
    ts = np.linspace(0.0, 3.0, 31)
    Y = sol.sol(ts)
    # the estimates stay at zero: without observer_bandwidth (None: no estimate) continuous() sets their
    # derivatives to 0.0, and DOP853's steps and dense output add h times zeros to zero: 0 exactly
    assert np.all(Y[19 + 8:] == 0.0)
    on = np.ones(4, dtype=bool)
    _, XI = robust._evaluate(0.0, x0[None], reference_jet(SADDLE, 0.0, 6)[None], np.zeros(4), on, np.zeros(4),
                             np.zeros(16), want_xi=True)
    # h - L is the integration's error (the exact closed loop is the augmented linear system)
    # tol: DOP853's error control at its rtol = atol = 1e-12 over its steps, entries up to max|y| (the
    # integrals too); expm's and the outputs' rounding, FEW_OPS of the outputs' scale
    tol = ode_bound(1e-12, 1e-12, len(sol.t) - 1, np.abs(sol.y).max()) + FEW_OPS * max(1.0, np.abs(Y[:19]).max())
    for i, (K, o, r) in enumerate(zip(robust.design.gains, _OFFSET, _DEGREE)):
        zeta0 = np.concatenate([[0.0], XI[0, o:o + r]])
        L = np.array([(scipy.linalg.expm(augmented_matrix(K) * t) @ zeta0)[1] for t in ts])
        h = np.array([robust._outputs(reference_jet(SADDLE, t, 6), Y[:19, k])[i] for k, t in enumerate(ts)])
        assert np.max(np.abs(h - L)) <= tol, i


def test_sampled_law_estimates_stay_zero_and_track_the_saddle(robust):
    res = hl.fly(MODEL, robust, hl.paper_initial_state(), 21.0, control_rate=100)
    assert res.ok, res.message
    st = robust.state
    # the prediction is the loop's own hold: the one-step mismatch is rounding only (the top
    # entries of the x, y chains are O(10^2) m/s^5, divided by T = 0.01 s at each level of
    # the recursion); what it changes in the input is rounding too
    assert np.max(np.abs(st["d_hat"])) <= 1e-5 and np.max(np.abs(st["c_hat"])) <= 1e-5
    t, x, z = res.t[-2], res.x[-2], st["z"]
    R = reference_jet(SADDLE, t, 6)[None]
    on = st["integrating"]
    u0 = robust._evaluate(t, x[None], R, z, on, np.zeros(4), np.zeros(16))
    du = robust._evaluate(t, x[None], R, z, on, st["d_hat"], st["c_hat"]) - u0
    # the estimates' effect through the law (the gains, sum|F| ~ 40, and the beta solve: LAW_CONDITION per
    # unit of an estimate) and each evaluation's own rounding (law_roundoff)
    estimate = max(np.abs(st["d_hat"]).max(), np.abs(st["c_hat"]).max())
    assert np.max(np.abs(du)) <= LAW_CONDITION * estimate + law_roundoff(u0)
    assert res.tracking_error(14.0).max() <= 2e-3  # the target: 2 mm over the last period


def test_constant_push_at_hover_leaves_no_offset():
    href = hl.Hover()
    push = Disturbance(load=(0.05, 0.0, 0.0))
    rc = hl.robust_controller(MODEL, href, 100.0)
    res = hl.fly(MODEL, rc, hl.hover_state([0.0, 0.0, 0.0]), 30.0, control_rate=100, disturbance=push)
    assert res.ok
    assert res.tracking_error(25.0).max() <= 1e-3
    # without integral action or estimate the same gains leave an offset: the test can fail
    plain = hl.robust_controller(MODEL, href, 100.0, integral=False, observer_bandwidth=None)
    res = hl.fly(MODEL, plain, hl.hover_state([0.0, 0.0, 0.0]), 30.0, control_rate=100, disturbance=push)
    assert res.tracking_error(25.0).max() > 1e-2


def test_reset_and_instants():
    rc = hl.robust_controller(MODEL, hl.Hover(), 100.0)
    x = hl.hover_state([0.1, 0.0, 0.0])
    u0 = rc(0.0, x)
    rc(0.01, x)
    with pytest.raises(InvalidInputError, match="increasing control instants"):
        rc(0.01, x)
    assert rc.state["t"] == 0.01 and np.any(rc.state["z"] != 0)
    rc.reset()
    assert rc.state["t"] is None and not np.any(rc.state["z"])
    np.testing.assert_array_equal(rc(0.0, x), u0)  # a reset law repeats its run


def test_bad_input():
    with pytest.raises(InvalidInputError, match="rate must be a positive"):
        hl.robust_controller(MODEL, SADDLE, 0)
    with pytest.raises(InvalidInputError, match="observer_bandwidth"):
        hl.robust_controller(MODEL, SADDLE, 100, observer_bandwidth=-1)
    with pytest.raises(InvalidInputError, match="substeps"):
        hl.robust_controller(MODEL, SADDLE, 100, substeps=3)
    with pytest.raises(InvalidInputError, match="limits must be an ActuatorLimits"):
        hl.robust_controller(MODEL, SADDLE, 100, limits=(1, 2))
    with pytest.raises(InvalidInputError, match="gains must be 'paper'"):
        hl.robust_controller(MODEL, SADDLE, 100, gains="fast")
    with pytest.raises(InvalidInputError, match="integral_poles"):
        hl.robust_controller(MODEL, SADDLE, 100, integral_poles=(-1.0,))
    rc = hl.robust_controller(MODEL, SADDLE, 100)
    with pytest.raises(InvalidInputError, match="sample-and-hold runs integrate by RK4 substeps.*drop them"):
        hl.fly(MODEL, rc, hl.paper_initial_state(), 1.0, rtol=1e-8)
    with pytest.raises(InvalidInputError, match="its own period"):
        hl.fly(MODEL, rc, hl.paper_initial_state(), 1.0, control_rate=50)


def test_mismatch_beats_the_paper_law():
    """The issue's mismatched vehicle (30 % heavier load, 10 % longer cable, 20 % more inertia,
    0.1 N on the drone, 0.05 N on the load): the robust law completes; the sampled-data paper
    law with the same gains is worse (docs/robust.md has the numbers)."""
    p = MODEL.params
    J = np.asarray(p.J_B)
    J = np.diag(J) if J.ndim == 2 else J
    true = hl.QuadLoad(dataclasses.replace(p, m_L=1.3 * p.m_L, l=1.1 * p.l, J_B=tuple(1.2 * J)))
    dist = Disturbance(load=(0.03, 0.0, -0.04), drone=(0.06, 0.08, 0.0))
    x0 = hl.paper_initial_state()
    rc = hl.robust_controller(MODEL, SADDLE, 100.0)
    res = hl.fly(true, rc, x0, 21.0, control_rate=100, disturbance=dist)
    assert res.ok, res.message
    err = res.tracking_error(14.0).max()
    sd = hl.SampledDataController(rc.controller, 100.0)
    ref = hl.fly(true, sd, x0, 21.0, control_rate=100, disturbance=dist)
    assert (not ref.ok) or ref.tracking_error(14.0).max() > err


def test_factory_and_monte_carlo_kind():
    rc = make_controller("robust", MODEL, SADDLE, rate=100.0, observer_bandwidth=10.0)
    assert isinstance(rc, hl.RobustController) and rc.design.observer_bandwidth == 10.0
    with pytest.raises(InvalidInputError):
        make_controller("robust", MODEL, SADDLE)


def test_estimate_helps_a_heavier_load():
    """A 50 % heavier load than modelled, from the reference's start at 200 Hz: the estimate
    brings the last-period error of integral action alone under 0.1 m (docs/robust.md: 0.0995 m
    and 0.144 m)."""
    from hierlin.quadload.flatness import reference_state
    plant = hl.QuadLoad(dataclasses.replace(MODEL.params, m_L=1.5 * MODEL.params.m_L))
    x0 = reference_state(SADDLE, 0.0)
    errs = {}
    for name, bw in (("estimate", 20.0), ("integral only", None)):
        rc = hl.robust_controller(MODEL, SADDLE, 200.0, observer_bandwidth=bw)
        res = hl.fly(plant, rc, x0, 14.0, control_rate=200)
        assert res.ok, (name, res.message)
        errs[name] = res.tracking_error(7.0).max()
    assert errs["estimate"] < 0.1 < errs["integral only"], errs


def test_the_paper_laws_monitors_stop_the_robust_law():
    """The saddle at T = 5 from eq. (18) meets det beta2 = 0 at 2.01 s: the robust law is watched
    by the same monitors and ends there with the same status, instead of flying on through the
    sign change (it used to end as NORM_DRIFT asking for M3 = -3055 N m)."""
    ref = hl.Saddle(5.0)
    paper = hl.fly(MODEL, hl.SampledDataController(hl.HierarchicalController(MODEL, ref), 200.0),
                        hl.paper_initial_state(), 15.0, control_rate=200)
    rc = hl.robust_controller(MODEL, ref, 200.0, gains="paper", integral=False, average=False)
    res = hl.fly(MODEL, rc, hl.paper_initial_state(), 15.0, control_rate=200)
    assert paper.status is hl.Status.SINGULAR_DECOUPLING and res.status is hl.Status.SINGULAR_DECOUPLING
    assert "det beta2" in res.message and abs(res.t_final - 2.01) < 0.02
    assert rc.monitor_specs() == rc.controller.monitor_specs()
    d = rc.evaluate_fast(0.0, hl.paper_initial_state())
    assert len(rc.monitor_values(0.0, hl.paper_initial_state(), d)) == len(rc.monitor_specs())


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_a_gap_between_instants_restarts_the_estimate(backend):
    rc = hl.robust_controller(MODEL, hl.Hover(), 100.0, observer_bandwidth=20.0, backend=backend)
    assert rc.backend == backend
    x = hl.hover_state([0.05, 0.0, 0.0])
    for t in (0.0, 0.01, 0.02):
        rc(t, x)
    st = rc._full_state()   # the Python step's attributes, or the C struct read back
    assert len(st["meas"]) == 1 and len(st["inputs"]) == 3 and st["gaps"] == 0
    rc(0.04, x)   # one instant skipped: the prediction from 0.02 does not reach 0.04
    st = rc._full_state()
    assert len(st["meas"]) == 1 and len(st["inputs"]) == 1 and st["gaps"] == 1   # histories start again
    assert np.all(np.isfinite(rc.state["d_hat"]))


@pytest.mark.parametrize("kw, match", [
    (dict(integral="no"), "integral must be True or False"),
    (dict(correct=1), "correct must be True or False"),
    (dict(max_substep=0), "max_substep must be a positive"),
    (dict(max_substep=float("nan")), "max_substep must be a positive"),
    (dict(max_substep=True), "max_substep must be a positive"),
    (dict(max_substep=0.1), "at most the period"),
    (dict(integral_window=True), "integral_window must be"),
    (dict(integral_window=-1.0), "integral_window must be positive"),
    (dict(observer_window=0), "observer_window must be"),
    (dict(backend="cython"), "backend must be 'auto', 'compiled' or 'python'"),
])
def test_more_bad_options(kw, match):
    with pytest.raises(InvalidInputError, match=match):
        hl.robust_controller(MODEL, SADDLE, 100.0, **kw)


def test_continuous_refuses_a_bad_controller_state():
    rc = hl.robust_controller(MODEL, SADDLE, 100.0)
    x = hl.paper_initial_state()
    with pytest.raises(InvalidInputError, match="s must be 12 finite numbers"):
        rc.continuous(0.0, x, np.zeros(13))
    with pytest.raises(InvalidInputError, match="non-finite"):
        rc.continuous(0.0, x, np.full(12, np.nan))


def test_the_loop_reads_the_rate_delay_and_limits_from_the_law():
    """simulate(plant, law, x0, t_end) flies the robust law held at the rate, with the delay and
    the limits it declares (law.sampling): the same run as with them passed again, and no
    warning; a loop option given wins over the declaration (and is warned of where it differs)."""
    import warnings
    from hierlin.sim.conditions import ActuatorLimits
    lim = ActuatorLimits(f_max=6.0)
    rc = hl.robust_controller(MODEL, SADDLE, 100.0, delay=0.02, limits=lim)
    assert rc.sampling.rate == 100.0 and rc.sampling.delay_periods == 2 and rc.sampling.limits == lim
    x0 = hl.paper_initial_state()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        a = hl.simulate(MODEL, rc, x0, 0.2)
        b = hl.fly(MODEL, rc, x0, 0.2, control_rate=100, delay=0.02, limits=lim)
    assert a.settings["control_rate_hz"] == 100.0 and a.settings["delay"] == 0.02
    assert a.settings["limits"] == repr(lim)
    np.testing.assert_array_equal(a.x, b.x)
    with pytest.warns(RuntimeWarning, match="built for 2"):
        c = hl.fly(MODEL, rc, x0, 0.2, delay=0.0)
    assert c.settings["delay"] == 0.0 and c.settings["control_rate_hz"] == 100.0


def test_limits_the_law_does_not_know_warn():
    from hierlin.sim.conditions import ActuatorLimits
    lim = ActuatorLimits(f_max=6.0)
    with pytest.warns(RuntimeWarning, match="predicts with other limits"):
        hl.fly(MODEL, hl.robust_controller(MODEL, SADDLE, 100.0), hl.paper_initial_state(), 0.05,
                    control_rate=100, limits=lim)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        hl.fly(MODEL, hl.robust_controller(MODEL, SADDLE, 100.0, limits=lim), hl.paper_initial_state(), 0.05,
                    control_rate=100, limits=lim)


def test_the_environment_refuses_a_law_of_another_rate():
    pytest.importorskip("gymnasium")
    from hierlin.envs import QuadLoadEnv
    with pytest.raises(InvalidInputError, match="built for 50 Hz"):
        QuadLoadEnv(mode="residual", controller=hl.robust_controller(MODEL, SADDLE, 50.0), control_rate=100.0)


def test_first_level_defect_is_kinematic():
    """delta_0 = 0 whatever e (h' is the measured velocity or the yaw rate from q, Omega_B): a
    residual of the outputs alone (measurement noise on x_L or the yaw) corrects nothing, and
    the other levels solve the rows 1..r-1 of e = Phi delta exactly."""
    from hierlin.control.robust import _DEGREE, _OFFSET, _defects, _phi
    rng = np.random.default_rng(5)
    T = 0.01
    e = np.zeros(16)
    e[list(_OFFSET)] = rng.normal(size=4)  # outputs only
    assert np.array_equal(_defects(e, T), np.zeros(16))
    delta = rng.normal(size=16)
    delta[list(_OFFSET)] = 0.0
    e = np.concatenate([_phi(r, T) @ delta[o:o + r] for o, r in zip(_OFFSET, _DEGREE)])
    # Phi's product and its triangular inverse's (2 x 25 operations) at the componentwise condition
    # | |Phi^-1| |Phi| | = 1.01 (T = 0.01, r = 6): roundoff(50, condition=1.01) of |delta|, within FEW_OPS
    np.testing.assert_allclose(_defects(e, T), delta, rtol=0, atol=FEW_OPS * np.abs(delta).max())


def test_filtered_corrections_survive_a_stepping_gust():
    """A random force on the load that steps every 0.1 s (sigma 0.02 N, an offset start: Monte
    Carlo sample 2 of benchmarks/robust.py without the noise): the raw differences of the
    corrections (correction_bandwidth=inf) turn each step into impulses and leave the regular
    set; filtered at 10 rad/s they fly it (docs/robust.md: singular at 10.5 s; 4.7 cm; at 50
    rad/s it leaves too, at 10.55 s, at the default 20 it flies, 3.2 cm: the trade-off table
    there is over 60 such flights)."""
    from hierlin.studies.montecarlo import MonteCarloSpec, _setup
    spec = MonteCarloSpec(controller="robust", period=7.0, t_end=21.0, rate=100.0, settle=14.0, position=0.1,
                          swing=0.05, velocity=0.05, m_L=0.15, l=0.05, inertia=0.1, force=0.02)
    _, _, x0, cond = _setup(spec, 2, 1)
    out = {}
    for cb in (math.inf, 10.0):
        rc = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, correction_bandwidth=cb)
        out[cb] = hl.fly(MODEL, rc, x0, 21.0, control_rate=100, disturbance=cond.disturbance)
    assert not out[math.inf].ok and out[math.inf].t[-1] < 21.0
    assert out[10.0].ok and out[10.0].tracking_error(14.0).max() < 0.1


def test_corrections_match_the_true_model():
    """The corrections c_j the estimate builds for a load 30 % heavier than the model against
    the exact ones, from an independent derivation: the kernel of the law built for the true
    load gives the true chain entries at the same state and jets, so c_j = xi_j(true) -
    xi_j(model). The x, y accelerations and jerks are mass-independent once the z chain
    follows its target ((z_L'' + g) p_x / p_z), so c_2 = c_3 = 0 exactly; c_4, c_5 are not.
    Before the predictions held layer 1's estimate (RobustController._offset) the law built
    c_2, c_3 of 0.25 m/s^2 and 1.3 m/s^3 there and c_5 of 35 against 5.4 m/s^5 (5.8 cm of
    last-period error instead of 1.1 cm at 20 rad/s). A fast estimate (200 rad/s, its
    corrections' rates at 50) so that its lag is small against the 15 % / 25 % tolerances on
    the upper levels (measured 8 % and 14 %)."""
    from hierlin.sim.plant_hold import compiled_hold
    from hierlin.sim.sampled import held_rhs, hold_interval
    true = hl.QuadLoad(dataclasses.replace(MODEL.params, m_L=1.3 * MODEL.params.m_L))
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=200.0, correction_bandwidth=50.0)
    exact = hl.robust_controller(true, SADDLE, 100.0, backend="python")
    hold = compiled_hold(true, None, math.inf)
    x, T = hl.paper_initial_state(), 0.01
    got, want, true_xi = [], [], []
    for k in range(2101):
        t = k * T
        u = law(t, x)
        if t >= 14.0:
            st = law.state
            xf = st["x_filtered"]
            R = reference_jet(SADDLE, t, law._ref_order)[None]
            refs = law._layer1(R, xf[None], st["z"], st["integrating"], st["c_hat"])
            _, xi_model = law._kernel(t, xf[None], refs.copy(), want_xi=True)
            _, xi_true = exact._kernel(t, xf[None], refs.copy(), want_xi=True)
            got.append(st["c_hat"])
            want.append((xi_true - xi_model)[0])
            true_xi.append(xi_true[0])
        if hold is not None:
            x, ok = hold(x, u, t, T, 10)
        else:
            x, ok = hold_interval(held_rhs(true, None), x, u, t, T / 10, 10)
        assert ok
    got, want, true_xi = np.array(got), np.array(want), np.array(true_xi)
    for o in (2, 8):   # the x and y chains: entries h .. h^(5) at o .. o + 5
        # zero but for the two kernels' rounding: each computes the entry (the law's arithmetic) with its own
        # masses, law_roundoff of the entries' scale
        np.testing.assert_allclose(want[:, o + 2:o + 4], 0.0, atol=law_roundoff(true_xi[:, o + 2:o + 4]))
        assert np.abs(got[:, o + 2]).max() < 0.01 and np.abs(got[:, o + 3]).max() < 0.05
        for j, tol in ((4, 0.15), (5, 0.25)):
            scale = np.abs(want[:, o + j]).max()
            assert scale > 0.5 and np.abs(got[:, o + j] - want[:, o + j]).max() < tol * scale


def test_measurement_filter_leaves_a_clean_flight_as_it_is():
    """Without noise or mismatch the filter's prior is the measurement: the default law (filter
    at 5 rad/s) and the raw one hold the same inputs (to rounding) over the saddle from eq. 18."""
    out = []
    for wf in (5.0, None):
        rc = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, measurement_filter=wf)
        out.append(hl.fly(MODEL, rc, hl.paper_initial_state(), 3.0, control_rate=100))
    assert out[0].ok and out[1].ok
    # two held runs that differ by rounding only (the filter's prior is the loop's own hold): the states
    # by tolerances.run_roundoff, the inputs by the law's sensitivity LAW_CONDITION to them and its rounding
    u_tol = LAW_CONDITION * run_roundoff(out[1]) + law_roundoff(out[1].u)
    np.testing.assert_allclose(out[0].u, out[1].u, rtol=0, atol=u_tol)


def test_measurement_filter_reduces_position_and_attitude_noise():
    """A hand-written sample-and-hold loop at hover (the model's own RK4 hold) feeding the law
    noisy measurements: the state the law uses (state["x_filtered"]) is within a third of the
    noise of the truth in x_L and q (kappa = 1 - exp(-5 / 100): the steady-state variance of
    the blend is kappa / (2 - kappa) = 0.026 of the noise's, std 0.16 of it)."""
    from hierlin.sim.sampled import held_rhs, hold_interval
    rng = np.random.default_rng(11)
    ref = hl.Hover()
    rc = hl.robust_controller(MODEL, ref, 100.0)
    rhs = held_rhs(MODEL, None)
    x = hl.hover_state([0.0, 0.0, 0.0])
    rc.reset()
    raw, filt = [], []
    for k in range(300):
        t = k / 100.0
        y = x.copy()
        y[7:10] += 0.002 * rng.normal(size=3)
        q = y[0:4] + 1e-3 * rng.normal(size=4)
        y[0:4] = q / np.linalg.norm(q)
        u = rc.control_unchecked(t, y)
        if k >= 100:
            raw.append(np.concatenate([y[7:10] - x[7:10], y[0:4] - x[0:4]]))
            xf = rc.state["x_filtered"]
            filt.append(np.concatenate([xf[7:10] - x[7:10], xf[0:4] - x[0:4]]))
        x, ok = hold_interval(rhs, x, u, t, 1e-3, 10)
        assert ok
    raw, filt = np.std(raw, axis=0), np.std(filt, axis=0)
    assert np.all(filt[0:3] < raw[0:3] / 3), (filt, raw)
    assert np.all(filt[3:7] < raw[3:7] / 3 + 1e-6), (filt, raw)


@pytest.mark.parametrize("bad", [-1.0, 0.0, float("nan"), math.inf, "5", True])
def test_measurement_filter_bad_values(bad):
    with pytest.raises(InvalidInputError, match="measurement_filter"):
        hl.robust_controller(MODEL, SADDLE, 100.0, measurement_filter=bad)


def test_delay_is_predicted_through():
    """Two periods of measurement delay, built into the law (delay=0.02 s at 100 Hz): the law
    predicts each measurement on to its instant with the inputs it held, so with the model's own
    plant it holds the inputs of the undelayed flight (to rounding), the estimate included; the
    law built for no delay, in the same loop, does not (and simulate warns)."""
    import warnings
    plain = hl.fly(MODEL, hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0),
                        hl.paper_initial_state(), 4.0, control_rate=100)
    rc = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, delay=0.02)
    delayed = hl.fly(MODEL, rc, hl.paper_initial_state(), 4.0, control_rate=100, delay=0.02)
    assert plain.ok and delayed.ok and rc.design.delay_periods == 2
    # the prediction takes the loop's own RK4 substeps: two held runs that differ by rounding only (the
    # states by tolerances.run_roundoff, the inputs by LAW_CONDITION times it and the law's rounding)
    u_tol = LAW_CONDITION * run_roundoff(plain) + law_roundoff(plain.u)
    np.testing.assert_allclose(delayed.u, plain.u, rtol=0, atol=u_tol)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        blind = hl.fly(MODEL, hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0),
                            hl.paper_initial_state(), 4.0, control_rate=100, delay=0.02)
    assert any("delays the measurement by 2" in str(w.message) for w in caught)
    assert np.abs(blind.u[: len(plain.u)] - plain.u[: len(blind.u)]).max() > 1e-3


@pytest.mark.parametrize("bad", [-0.01, float("nan"), math.inf, "0.01", True, 11.0])
def test_delay_bad_values(bad):
    with pytest.raises(InvalidInputError, match="delay"):
        hl.robust_controller(MODEL, SADDLE, 100.0, delay=bad)


def test_loop_checks_hold_for_every_held_loop():
    """The law-for-loop checks: limits the loop does not apply warn (both ways), a delay that is
    not whole periods warns, the slack cable's loop refuses another rate as the rigid plant's
    does, and the Gymnasium env refuses a law built for a delay it does not have."""
    import warnings
    from hierlin.envs import QuadLoadEnv
    from hierlin.sim.conditions import SampleAndHold
    law = hl.robust_controller(MODEL, SADDLE, 100.0, limits=ActuatorLimits(f_max=8.0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the loop's conditions stated whole (no limits), not taken from the law's declaration
        hl.simulate(MODEL, law, hl.paper_initial_state(), 0.05, sampling=SampleAndHold(100.0))
        hl.fly(MODEL, hl.robust_controller(MODEL, SADDLE, 100.0), hl.paper_initial_state(), 0.05,
                    control_rate=100, delay=0.003)
    text = " ".join(str(w.message) for w in caught)
    assert "the loop does not apply (limits=None)" in text and "0.3 control periods" in text
    slack = hl.SlackCableQuadLoad()
    with pytest.raises(InvalidInputError, match="rate = 100 Hz"):
        hl.fly(slack, hl.robust_controller(slack, SADDLE, 100.0), hl.paper_initial_state(), 0.1, control_rate=200)
    with pytest.raises(InvalidInputError, match="measurement delay of 2"):
        QuadLoadEnv(controller=hl.robust_controller(MODEL, SADDLE, 100.0, delay=0.02), mode="residual",
                    control_rate=100)


def test_a_refused_instant_leaves_the_law_as_it_was_and_the_measurement_is_copied():
    """A SingularStateError at an instant restores the integrals, modes, estimates and
    histories of before it; the law keeps its own copy of each measurement (a loop that reuses
    one buffer flies as one that hands fresh arrays)."""
    rc = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0, measurement_filter=None)
    x = hl.paper_initial_state()
    for k in range(5):
        rc(k / 100.0, x)
    before = rc.state
    bad = x.copy()
    bad[0:4] = [np.cos(0.25 * np.pi), np.sin(0.25 * np.pi), 0.0, 0.0]   # 90 deg roll: R(3,3) = 0
    with pytest.raises(hl.SingularStateError):
        rc.control_unchecked(0.05, bad)
    after = rc.state
    for k in ("z", "integrating", "d_hat", "c_hat"):
        assert np.array_equal(before[k], after[k]), k
    assert after["t"] == before["t"] and len(rc._meas) == 1 and len(rc._inputs) == rc._inputs.maxlen == 3
    # one buffer, rewritten every instant, against fresh copies
    plant = hl.QuadLoad(dataclasses.replace(MODEL.params, m_L=1.3 * MODEL.params.m_L))
    fresh = hl.fly(plant, hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0), x, 0.5,
                        control_rate=100)
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=20.0)
    buf = np.empty(19)

    class Reuse:
        rate, design, limits = law.rate, law.design, law.limits

        def reset(self):
            law.reset()

        def control_unchecked(self, t, y):
            buf[:] = y
            return law.control_unchecked(t, buf)

        def __getattr__(self, name):
            return getattr(law, name)

    reused = hl.fly(plant, Reuse(), x, 0.5, control_rate=100)
    np.testing.assert_array_equal(reused.u, fresh.u)


def test_a_long_window_predicts_with_the_plain_input():
    """An estimate window of more than 2 periods predicts with the plain held input (no
    offsets, nothing added back): held over 3 periods, the offsets made the estimate at 120
    rad/s diverge near the saddle's half period (4 of 4 noisy flights of the nominal vehicle
    lost at 3.6 s); with the plain input it flies, as the law did before the offsets."""
    noise = MeasurementNoise(position=5e-4, attitude=2e-4, seed=0)
    for window, offsets in ((2, True), (3, False)):
        law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=120.0, observer_window=window)
        res = hl.fly(MODEL, law, hl.paper_initial_state(), 7.0, control_rate=100, noise=noise)
        assert res.ok, (window, res.message)
        held = np.array([d for _, _, d in law._full_state()["inputs"]])
        assert np.any(held != 0.0) == offsets
