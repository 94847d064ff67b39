"""Rotors and motors: allocation, the saturation policy (hand-computed cases), motor lag against
its closed form, RotorQuadLoad against QuadLoad as tau -> 0, every shipped controller on it,
the loops that refuse it, and the certificate within rotor limits."""
import math

import numpy as np
import pytest
import scipy.integrate
from hypothesis import given, settings, strategies as st
from fuzzing import examples

import hierlin as hl
from hierlin.control.protocols import declared_flight_kernel
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import flat_reference, reference_state
from hierlin.sim.conditions import MeasurementNoise
from hierlin.vehicles.rotors import HOVER_TABLE2, allocation, motor_rates, rotor_thrusts, saturate, wrench
from tolerances import law_roundoff, roundoff

LAYOUT = hl.RotorLayout()
LIMITS = hl.RotorLimits()
F_HOVER = 4 * HOVER_TABLE2  # 2.943 N
HEADROOM = LIMITS.t_max - HOVER_TABLE2  # 0.367875 N per rotor above hover

#: The slack that ``rotors._interval`` grants an empty interval of the yaw moment (N m): it
#: accepts a > b by up to this much (its ``a <= b + 1e-15``), then clips M3 to b.
INTERVAL_SLACK = 1e-15


def allocation_tol(layout, scale=1.0):
    """The rounding of thrusts and wrenches computed through the allocation of ``layout``, for
    values of size ``scale`` (N, N m): A^-1 by LU with partial pivoting (a 4x4: ~n^3 = 64
    operations) and the 4-term products (8), at the condition kappa_inf(A) = |A|_inf |A^-1|_inf
    (92 for the default X layout, 84 for +, 101 at arm 0.12 m and kappa 0.013 m):
    roundoff(72, condition=kappa_inf, scale=scale), 1.7e-12 at scale 1 for the X layout."""
    A, _ = allocation(layout)
    return roundoff(72, condition=float(np.linalg.cond(A, np.inf)), scale=scale)


def saturation_tol(layout, u):
    """The rounding of :func:`saturate`'s result for the command ``u``, on its rotor thrusts (N)
    and on [f, M]: the allocation's (72 operations), the fraction's and the interval's (~30, on
    thrusts of the command's size), at kappa_inf(A): roundoff(102, condition=kappa_inf,
    scale=max(1, max|u|)) (6e-12 at hover thrust, 1.2e-11 at |u| = 6 for the X layout); plus
    the interval's own slack, :data:`INTERVAL_SLACK` of the yaw moment carried into a thrust by
    |A^-1[:, 3]| = 1 / (4 kappa) = 15.6 /m (1.6e-14 N)."""
    A, Ai = allocation(layout)
    scale = max(1.0, float(np.max(np.abs(u))))
    return (roundoff(102, condition=float(np.linalg.cond(A, np.inf)), scale=scale)
            + INTERVAL_SLACK * float(np.abs(Ai[:, 3]).max()))


@pytest.mark.parametrize("config", ["x", "+"])
def test_allocation_round_trip(config):
    layout = hl.RotorLayout(config=config, arm=0.12, kappa=0.013)
    A, Ai = allocation(layout)
    np.testing.assert_allclose(A @ Ai, np.eye(4), atol=allocation_tol(layout))
    u = np.random.default_rng(3).normal(size=(50, 4))
    np.testing.assert_allclose(wrench(rotor_thrusts(u, layout), layout), u,
                               atol=allocation_tol(layout, float(np.abs(u).max())))
    # each rotor's moment is r_i x (t_i e3), its yaw -spin_i kappa t_i
    for i, r in enumerate(layout.positions):
        # tol: exact: both sides are arm * sin(theta) and -(arm * cos(theta)) of the same angles (the cross
        # product with e3 multiplies by exact 1s and 0s); 1e-15 (70 ulp of 0.085) allows no rounding
        np.testing.assert_allclose(A[1:3, i], np.cross(r, [0, 0, 1])[0:2], atol=1e-15)
        assert A[3, i] == -layout.spins[i] * layout.kappa


def test_plus_layout_rolls_with_the_side_rotors_only():
    t = rotor_thrusts([F_HOVER, 0.02, 0.0, 0.0], hl.RotorLayout(config="+"))
    # rotors at 0, 90, 180, 270 deg: roll about x uses the rotors at +-90 deg (on the y axis)
    # sin(pi) = 1.2e-16, cos(pi / 2) = 6e-17: A is not exactly the + pattern, and A^-1 rounds
    tol = allocation_tol(hl.RotorLayout(config="+"), F_HOVER)
    np.testing.assert_allclose(t[[0, 2]], F_HOVER / 4, atol=tol)
    np.testing.assert_allclose(t[1] - t[3], 0.02 / 0.1, atol=tol)


def test_coefficients_give_the_ratio():
    k_f, k_m = 2.3e-8, 7.8e-11  # the Crazyflie 2.0's (module docstring of hierlin.vehicles.rotors)
    assert hl.RotorLayout.from_coefficients(k_f, k_m).kappa == k_m / k_f  # the same one division: exact


def test_saturate_leaves_a_feasible_command_alone():
    u = np.array([F_HOVER, 0.01, -0.02, 0.005])
    np.testing.assert_array_equal(saturate(u, LAYOUT, LIMITS), u)


def test_yaw_yields_first():
    # pure yaw: t_i = f/4 -+ M3 / (4 kappa); the rotors that rise reach t_max at
    # M3 = 4 kappa (t_max - f/4)
    out = saturate([F_HOVER, 0.0, 0.0, 0.05], LAYOUT, LIMITS)
    np.testing.assert_allclose(out, [F_HOVER, 0.0, 0.0, 4 * 0.016 * HEADROOM], atol=saturation_tol(LAYOUT, out))


def test_yaw_gets_what_roll_leaves():
    # roll 0.05 raises rotors 1, 2 by d_r = M1 / (4 d / sqrt 2); positive yaw raises 2 and 4:
    # rotor 2 reaches t_max at d_y = headroom - d_r, M3 = 4 kappa d_y
    d_r = 0.05 / (4 * 0.1 / math.sqrt(2))
    out = saturate([F_HOVER, 0.05, 0.0, 0.05], LAYOUT, LIMITS)
    tol = saturation_tol(LAYOUT, out)
    np.testing.assert_allclose(out, [F_HOVER, 0.05, 0.0, 4 * 0.016 * (HEADROOM - d_r)], atol=tol)
    assert rotor_thrusts(out, LAYOUT)[1] == pytest.approx(LIMITS.t_max, abs=tol)


def test_roll_pitch_scaled_along_their_direction_after_yaw():
    # the largest roll with f kept: two rotors at t_max, M1 = 4 (d / sqrt 2) headroom; no yaw left
    out = saturate([F_HOVER, 0.2, 0.0, 0.01], LAYOUT, LIMITS)
    np.testing.assert_allclose(out, [F_HOVER, 4 * 0.1 / math.sqrt(2) * HEADROOM, 0.0, 0.0],
                               atol=saturation_tol(LAYOUT, out))
    out = saturate([F_HOVER, 0.2, 0.1, 0.0], LAYOUT, LIMITS)
    # the tilt direction is kept: out = [f, s 0.2, s 0.1, M3], and 0.2 is 2 x 0.1 in binary, so
    # s 0.2 = 2 (s 0.1) bit for bit and the quotient is exactly 2
    assert out[1] / out[2] == 2.0
    assert out[0] == F_HOVER


def test_thrust_yields_last():
    out = saturate([5.0, 0.01, 0.0, 0.0], LAYOUT, LIMITS)
    np.testing.assert_allclose(out, [4 * LIMITS.t_max, 0.0, 0.0, 0.0],
                               atol=saturation_tol(LAYOUT, [5.0, 0.01, 0.0, 0.0]))  # every rotor at t_max
    out = saturate([-1.0, 0.0, 0.0, 0.0], LAYOUT, LIMITS)
    # exact: f clips to 4 t_min = 0, and every thrust, fraction and interval end is a product of an exact 0
    np.testing.assert_array_equal(out, 0.0)


def test_saturated_commands_are_within_the_limits():
    rng = np.random.default_rng(11)
    for _ in range(200):
        u = np.array([rng.uniform(-1, 6), *rng.normal(scale=0.1, size=2), rng.normal(scale=0.03)])
        t = rotor_thrusts(saturate(u, LAYOUT, LIMITS), LAYOUT)
        tol = saturation_tol(LAYOUT, u)
        assert np.all(t >= LIMITS.t_min - tol) and np.all(t <= LIMITS.t_max + tol)


@settings(max_examples=examples(200), deadline=None, derandomize=True)
@given(st.floats(-1.0, 6.0), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.1, 0.1),
       st.sampled_from(["x", "+"]))
def test_saturation_is_feasible_idempotent_and_keeps_priorities(f, m1, m2, m3, config):
    layout = hl.RotorLayout(config=config)
    u = np.array([f, m1, m2, m3])
    out = saturate(u, layout, LIMITS)
    t = rotor_thrusts(out, layout)
    # tol: saturation_tol(layout, u) is at most 1.2e-11 N here (|u| <= 6, kappa_inf <= 92); 1e-9 kept, looser
    assert np.all(t >= LIMITS.t_min - 1e-9) and np.all(t <= LIMITS.t_max + 1e-9)
    # feasible: left alone, or, where out's thrusts overshoot a limit by their rounding (<= 1.2e-11 N),
    # moved by at most |A|_inf = 4 times that in [f, M] (5e-11). tol: 1e-9 kept, looser
    np.testing.assert_allclose(saturate(out, layout, LIMITS), out, atol=1e-9)
    assert out[0] == min(max(f, 0.0), 4 * LIMITS.t_max)  # the thrust yields only to its own bounds
    # roll/pitch only shrink, along their direction (the yaw yields to them: it may even be moved
    # off a zero command when that buys roll/pitch, e.g. f = 1 N, M1 = M2 = 0.25 N m)
    s = np.hypot(out[1], out[2]) / max(np.hypot(m1, m2), 1e-300)
    # tol: the fraction is <= 1 exactly (min(s, 1)); out[1:3] = s m rounded, two hypot, a quotient: 5
    # roundings, 1.1e-15 relative; 1e-12 kept, looser
    assert s <= 1 + 1e-12
    # tol: s m against out[1:3] = s' m, s = s' to the 5 roundings above: 1.1e-15 x |m| <= 0.3; 1e-12 kept, looser
    np.testing.assert_allclose(out[1:3], s * np.array([m1, m2]), atol=1e-12)


def test_bad_rotor_arguments_are_refused():
    with pytest.raises(InvalidInputError, match="config"):
        hl.RotorLayout(config="h")
    with pytest.raises(InvalidInputError, match="spins"):
        hl.RotorLayout(spins=(1, 1, 1, -1))
    with pytest.raises(InvalidInputError, match="arm"):
        hl.RotorLayout(arm=-0.1)
    with pytest.raises(InvalidInputError, match="t_max > t_min"):
        hl.RotorLimits(t_max=0.5, t_min=0.6)
    with pytest.raises(InvalidInputError, match="tau"):
        hl.RotorQuadLoad(tau=0.0)
    with pytest.raises(InvalidInputError, match=r"extend_state"):
        hl.RotorQuadLoad().validate_state(hl.paper_initial_state())


def test_motor_lag_step_response_is_the_closed_form():
    plant = hl.RotorQuadLoad(limits=None, tau=0.02)
    x0 = plant.extend_state(hl.paper_initial_state())
    u = np.array([F_HOVER * 1.2, 0.002, -0.001, 0.0005])
    sol = scipy.integrate.solve_ivp(lambda t, x: plant.dynamics_unchecked(x, u), (0, 0.1), x0,
                                    method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    ts = np.linspace(0, 0.1, 21)
    cmd = rotor_thrusts(u, LAYOUT)
    expect = cmd + (x0[19:23] - cmd) * np.exp(-ts / 0.02)[:, None]
    # tol: the sum of the accepted local errors, ode_bound(1e-11, 1e-12, 13 steps, thrusts <= 1.2 N) = 1.3e-10
    # (measured 1.2e-11), but SciPy's error norm is the RMS over the 23 entries, so one entry may carry
    # sqrt(23) = 4.8 times its share: 6.2e-10; 1e-9 kept, looser
    np.testing.assert_allclose(sol.sol(ts)[19:23].T, expect, atol=1e-9)
    np.testing.assert_allclose(motor_rates(x0[19:23], cmd, 0.02), (cmd - x0[19:23]) / 0.02)


def _hierarchical_runs(tau):
    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, hl.Saddle(7.0))
    x0 = hl.paper_initial_state()
    plain = hl.fly(model, ctrl, x0, 2.0, control_rate=200, max_substep=2e-4, integrator="python")
    plant = hl.RotorQuadLoad(limits=None, tau=tau)
    rotor = hl.fly(plant, ctrl, plant.extend_state(x0, ctrl(0.0, x0)), 2.0, control_rate=200, max_substep=2e-4)
    assert plain.ok and rotor.ok
    np.testing.assert_array_equal(rotor.t, plain.t)
    return float(np.max(np.abs(rotor.x[:, 7:10] - plain.x[:, 7:10])))


def test_rotor_plant_tends_to_quadload_as_tau_vanishes():
    # the motor lag delays the applied wrench by about tau: the load's path differs by O(tau);
    # at tau = 1 ms by less than 5 mm over 2 s of the saddle's transient at 200 Hz (measured
    # 3.2 mm), and the difference shrinks linearly with tau (measured 12.7 mm at 4 ms)
    e1, e4 = _hierarchical_runs(1e-3), _hierarchical_runs(4e-3)
    assert e1 < 5e-3
    assert 3.0 < e4 / e1 < 5.0


def test_result_carries_the_rotor_thrusts_within_the_limits():
    model = hl.QuadLoad()
    ref = hl.Saddle(7.0)  # asks for 1.67 x hover on a rotor: within 1.5 x the rotors saturate (from 1.3 s)
    ctrl = hl.robust_controller(model, ref, 100.0)
    x0 = reference_state(ref, 0.0)
    plant = hl.RotorQuadLoad()
    res = hl.fly(plant, ctrl, plant.extend_state(x0), 2.0, control_rate=100)
    assert res.x.shape[1] == 23 and res.settings["controller"] == "RobustController"
    thrusts = res.x[:, 19:23]
    # The commanded thrusts are clipped into [0, t_max] exactly (RotorQuadLoad.commanded_thrusts);
    # over a substep h RK4 maps a motor's t to cmd + (t - cmd) R(h / tau), R(0.05) = 0.951 in (0, 1):
    # a convex combination, inside the limits but for its rounding, ~15 operations on values <= t_max
    # per substep over n_rhs / 4 substeps: roundoff(15 * 2000, scale=t_max) = 4e-13.
    # tol: 1e-9 kept, looser than that
    assert thrusts.max() <= LIMITS.t_max + 1e-9 and thrusts.min() >= -1e-9
    assert thrusts.max() > LIMITS.t_max - 1e-3  # it did saturate
    assert np.max(rotor_thrusts(res.u, LAYOUT)) > LIMITS.t_max  # the command asked for more
    # the tension from the rotor states, as the run's own: its ~50 operations (R e3, p', the wrench A t), at
    # condition 10 (m_B l |p'|^2 - f (p, R e3) cancels), of the tensions' scale
    tension = plant.monitor_values(res.t, res.x, res.u)[:, 0][np.arange(len(res.t))]
    np.testing.assert_allclose(res.tension, tension, rtol=0,
                               atol=roundoff(50, condition=10, scale=max(1.0, float(np.abs(tension).max()))))


def _controllers(model, ref):
    return {
        "hierarchical": hl.HierarchicalController(model, ref),
        "sampled": hl.SampledDataController(hl.HierarchicalController(model, ref), rate=100.0),
        "geometric": hl.GeometricController(model, ref),
        "hover_lqr": hl.HoverLQR(model, ref),
        "robust": hl.robust_controller(model, ref, 100.0),
    }


@pytest.mark.parametrize("name", ["hierarchical", "sampled", "geometric", "hover_lqr", "robust"])
def test_every_shipped_controller_flies_the_rotor_plant(name):
    model = hl.QuadLoad()
    ref = hl.Saddle(12.0)
    ctrl = _controllers(model, ref)[name]
    plant = hl.RotorQuadLoad()
    x0 = plant.extend_state(reference_state(ref, 0.0))
    res = hl.fly(plant, ctrl, x0, 1.0, control_rate=100)
    assert res.ok, res.message
    # the compiled flight flies the laws that declare it (the compiled linearizing laws,
    # tests/test_rotors_compiled.py, and the robust law, tests/test_robust_flight.py)
    fk = declared_flight_kernel(ctrl)
    compiled = fk is not None and fk.law.kernel_handle() is not None
    assert compiled == (name in ("hierarchical", "sampled", "robust"))
    assert res.settings["integrator"] == "sample-and-hold RK4" + (", compiled" if compiled else "")
    assert np.max(res.tracking_error()) < 0.5


def test_noise_and_delay_reach_the_measured_state_only():
    model = hl.QuadLoad()
    ctrl = hl.robust_controller(model, hl.Saddle(12.0), 100.0)
    plant = hl.RotorQuadLoad()
    x0 = plant.extend_state(reference_state(hl.Saddle(12.0), 0.0))
    noise = MeasurementNoise(position=1e-3, seed=4)
    a = hl.fly(plant, ctrl, x0, 0.5, control_rate=100, noise=noise, delay=0.01)
    b = hl.fly(plant, ctrl, x0, 0.5, control_rate=100, noise=noise, delay=0.01)
    assert a.ok and np.array_equal(a.x, b.x)
    assert np.std(noise.std_for(plant)[19:]) == 0.0


def test_loops_that_cannot_fly_it_refuse_with_the_reason():
    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, hl.Saddle(7.0), backend="compiled")
    plant = hl.RotorQuadLoad()
    x0 = plant.extend_state(hl.paper_initial_state())
    with pytest.raises(InvalidInputError, match="integrator='compiled' without control_rate"):
        hl.simulate(plant, ctrl, x0, 0.1, integrator="compiled")
    with pytest.raises(InvalidInputError, match="extend_state"):
        hl.fly(plant, ctrl, hl.paper_initial_state(), 0.1, control_rate=100)
    fast = hl.RotorQuadLoad(tau=2e-4)  # RK4 at the default 1 ms substep would blow up on the motors
    with pytest.raises(InvalidInputError, match=r"max_substep = 0.001 s is longer than RotorQuadLoad's stable RK4 "
                                                r"substep 0.0005 s"):
        hl.fly(fast, ctrl, fast.extend_state(hl.paper_initial_state()), 0.1, control_rate=100)
    # the continuous SciPy loop flies it (the default picks it)
    res = hl.simulate(plant, ctrl, x0, 0.2)
    assert res.ok and res.settings["integrator"] == "python"


@pytest.mark.parametrize("period, flyable", [(6.0, False), (12.0, True)])
def test_certificate_within_rotor_limits(period, flyable):
    cert = hl.certify(hl.Saddle(period), rotors=(LAYOUT, LIMITS), search=False)
    assert cert.flyable is flyable
    assert cert.regular
    if flyable:
        assert cert.first_violation is None
        return
    where, t, quantity, value, limit = cert.first_violation
    # T = 6 s: rotor 2 would have to pull (a negative thrust) at t = 0.156 s
    assert where == "reference" and quantity == "rotor 2 thrust [N] below t_min"
    assert value < limit == LIMITS.t_min
    # the flat map's [f, M] at that time gives that rotor thrust
    u = flat_reference(hl.Saddle(period), t).u[0]
    # the certificate's flat map is batched over its samples, this one scalar: the law's evaluation at
    # xi = 0 two ways, law_roundoff(u) on each input, carried into rotor 2 by sum_j |A^-1[1, j]| = 23;
    # absolute: the thrust is a difference that cancels to ~0 there (-5e-4 N of terms up to 0.76 N)
    _, Ai = allocation(LAYOUT)
    assert rotor_thrusts(u, LAYOUT)[1] == pytest.approx(value, abs=law_roundoff(u) * float(np.abs(Ai[1]).sum()))
    assert "NOT FLYABLE" in cert.describe()


def test_certificate_refuses_bad_rotors():
    with pytest.raises(InvalidInputError, match="rotors must be a pair"):
        hl.certify(hl.Saddle(7.0), rotors=LIMITS, search=False)
