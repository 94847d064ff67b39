"""Aerodynamics and wind: the Dryden turbulence's variance, autocorrelation and spectrum against
MIL-F-8785C (seeded, long records), the same seed giving the same wind, drag against the
terminal velocity's closed form, and the loops that take (or refuse) it."""
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

import hierlin as hl
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import reference_state
from hierlin.sim.sampled import held_rhs
from hierlin.vehicles.wind import SEVERITY_W20, dryden_autocorrelation, dryden_parameters, dryden_psd
from tolerances import roundoff

LONG = dict(duration=20000.0, dt=0.05)


def test_dryden_parameters_are_the_mil_formulas():
    P = dryden_parameters(10 * 0.3048, SEVERITY_W20["light"])
    # h = 10 ft: 0.177 + 0.000823 h = 0.18523; W20 = 15 kt = 7.71666 m/s
    assert P["sigma_w"] == pytest.approx(0.771666, rel=1e-5)
    assert P["sigma_u"] == pytest.approx(0.771666 / 0.18523 ** 0.4, rel=1e-5)
    assert P["L_u"] == pytest.approx(10 / 0.18523 ** 1.2 * 0.3048, rel=1e-5)
    assert P["L_w"] == pytest.approx(3.048)
    assert SEVERITY_W20["moderate"] == pytest.approx(2 * SEVERITY_W20["light"])


@pytest.mark.parametrize("severity", ["light", "moderate"])
def test_dryden_variance_and_autocorrelation_match_the_spectra(severity):
    # 20000 s is some 2600 correlation times L_u / V of the u component: the sample variance's
    # relative standard error is about sqrt(2 L / (V T)) = 3 %; tolerances are 4 of them
    d = hl.Dryden(severity=severity, seed=7, **LONG)
    P = d.parameters()
    _, U = d.series()
    comps = [("u", P["sigma_u"], P["L_u"], True), ("v", P["sigma_v"], P["L_v"], False),
             ("w", P["sigma_w"], P["L_w"], False)]
    for j, (name, s, L, lon) in enumerate(comps):
        x = U[:, j]
        tol = 4 * math.sqrt(2 * L / (P["V"] * LONG["duration"]))
        assert np.var(x) == pytest.approx(s ** 2, rel=max(tol, 0.02)), name
        for tau_c in (0.25, 1.0, 2.0):  # lags in correlation times L / V
            k = int(round(tau_c * L / P["V"] / LONG["dt"]))
            r = np.mean(x[:-k] * x[k:])
            expect = dryden_autocorrelation(k * LONG["dt"], s, L, P["V"], lon)
            assert r == pytest.approx(expect, abs=max(tol, 0.02) * s ** 2), (name, tau_c)


def test_dryden_psd_matches_mil_spectrum():
    d = hl.Dryden(severity="light", seed=2, duration=20000.0, dt=0.02)
    P = d.parameters()
    _, U = d.series()
    f, S = scipy.signal.welch(U, fs=1 / 0.02, nperseg=2 ** 14, axis=0)  # one-sided, per Hz
    for j, (s, L, lon) in enumerate(((P["sigma_u"], P["L_u"], True), (P["sigma_v"], P["L_v"], False),
                                     (P["sigma_w"], P["L_w"], False))):
        corner = P["V"] / L / (2 * math.pi)  # Hz
        band = (f > 0.3 * corner) & (f < min(10 * corner, 5.0))
        expect = dryden_psd(2 * math.pi * f[band], s, L, P["V"], lon) * 2 * math.pi  # per rad/s -> per Hz
        ratio = S[band, j] / expect
        assert np.median(ratio) == pytest.approx(1.0, abs=0.1), j
        assert np.all(np.abs(np.log(ratio)) < 1.0), j


def test_same_seed_same_wind():
    a = hl.Wind(mean=(1.0, 0.5, 0.0), turbulence=hl.Dryden(severity="moderate", seed=3, duration=10.0))
    b = hl.Wind(mean=(1.0, 0.5, 0.0), turbulence=hl.Dryden(severity="moderate", seed=3, duration=10.0))
    c = hl.Wind(mean=(1.0, 0.5, 0.0), turbulence=hl.Dryden(severity="moderate", seed=4, duration=10.0))
    ts = np.linspace(0, 10, 101)
    wa = np.array([a.velocity(t) for t in ts])
    assert np.array_equal(wa, np.array([b.velocity(t) for t in ts]))
    assert not np.allclose(wa, np.array([c.velocity(t) for t in ts]))


def test_gust_and_constant_wind():
    w = hl.Wind(mean=(2.0, 0.0, 0.0), gust=(0.0, 1.0, 0.0), gust_start=1.0, gust_duration=2.0)
    np.testing.assert_allclose(w.velocity(0.5), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(w.velocity(2.0), [2.0, 1.0, 0.0])  # the gust's peak, mid-way
    # tol: (1 - cos(fl(pi/2))) / 2: cos there = 6.1e-17 (pi/2's rounding), libm's cos within an ulp, 3 roundings
    # of 1: 4 eps / 2 = 4.4e-16 (measured 5.6e-17)
    np.testing.assert_allclose(w.velocity(1.5), [2.0, 0.5, 0.0], atol=1e-15)


def test_drag_in_still_air_and_in_wind_at_rest():
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(3.0, 0.0, 0.0)), rotor_drag=0.0)
    x = hl.paper_initial_state()
    F_L, F_B = aero.forces(0.0, x, 1.0)
    # tol: at rest in a 3 m/s wind: -(1/2) rho C_d A sqrt(9) (-3), sqrt(9) = 3 exactly, against the same 5
    # factors in another order: 5 roundings, 5 eps / 2 = 5.6e-16 relative (measured 2.2e-16); the zeros exact
    np.testing.assert_allclose(F_L, [0.5 * 1.225 * aero.load_cda * 9.0, 0, 0], rtol=1e-14)
    # tol: as F_L: 5 roundings, 5.6e-16 relative
    np.testing.assert_allclose(F_B, [0.5 * 1.225 * aero.drone_cda * 9.0, 0, 0], rtol=1e-14)
    # rotor drag acts in the rotor plane only: a vertical airspeed gives none
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(0.0, 0.0, -2.0)), drone_cda=0.0, load_cda=0.0)
    # tol: exact: q = (1, 0, 0, 0) gives the rotor axis e = (0, 0, 1) exactly, so b - (b, e) e = 0 exactly
    np.testing.assert_allclose(aero.forces(0.0, x, 1.0)[1], 0.0, atol=1e-15)
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(0.0, 2.0, 0.0)), drone_cda=0.0, load_cda=0.0)
    # tol: exact: e = (0, 0, 1), b = (0, -2, 0): (b, e) = 0 and -k b_y = 2 k, one exact product
    np.testing.assert_allclose(aero.forces(0.0, x, 1.0)[1], [0.0, 2.0 * aero.rotor_drag, 0.0], atol=1e-15)


@pytest.mark.parametrize("which", ["load", "drone", "both"])
def test_terminal_velocity_of_a_falling_vehicle(which):
    # no thrust, the cable vertical: the two bodies fall together until the drag balances the
    # weight, (m_B + m_L) g = 1/2 rho (C_d A) v_t^2
    cda = {"load": (0.02, 0.0), "drone": (0.0, 0.03), "both": (0.02, 0.03)}[which]
    aero = hl.Aerodynamics(load_cda=cda[0], drone_cda=cda[1], rotor_drag=0.0)
    model = hl.QuadLoad()
    rhs = held_rhs(model, None, aero)
    u = np.zeros(4)
    sol = scipy.integrate.solve_ivp(lambda t, x: rhs(t, x, u), (0, 20.0), hl.paper_initial_state(),
                                    method="DOP853", rtol=1e-10, atol=1e-12)
    P = model.params
    v_t = math.sqrt(2 * P.m_total * P.g / (1.225 * sum(cda)))
    assert sol.y[12, -1] == pytest.approx(-v_t, rel=1e-6)


def _saddle(aero, integrator="auto"):
    model = hl.QuadLoad()
    ref = hl.Saddle(7.0)
    ctrl = hl.robust_controller(model, ref, 100.0)
    return hl.fly(model, ctrl, reference_state(ref, 0.0), 1.0, control_rate=100, aero=aero,
                       integrator=integrator)


def test_wind_in_the_sample_and_hold_loop():
    aero = hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden(severity="light", seed=1, duration=2.0)))
    a, b = _saddle(aero), _saddle(aero, integrator="python")   # the robust law's C flight, the Python loop
    assert a.ok and np.array_equal(a.x, b.x)
    assert a.settings["integrator"] == "sample-and-hold RK4, compiled" and "Dryden" in a.settings["aero"]
    still = _saddle(None)
    assert np.max(np.abs(a.x - still.x)) > 1e-4  # the wind moved it
    # the compiled flight's drag and wind are checked against this loop in tests/test_rotors_compiled.py;
    # a law that declares no compiled flight (the robust law on its Python backend) is refused by it
    model, ref = hl.QuadLoad(), hl.Saddle(7.0)
    with pytest.raises(InvalidInputError, match="RobustController has none"):
        hl.fly(model, hl.robust_controller(model, ref, 100.0, backend="python"), reference_state(ref, 0.0), 1.0,
               control_rate=100, aero=aero, integrator="compiled")


def test_wind_on_the_rotor_plant():
    model = hl.QuadLoad()
    ref = hl.Saddle(12.0)
    plant = hl.RotorQuadLoad()
    ctrl = hl.robust_controller(model, ref, 100.0)
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(1.0, 0.0, 0.0), gust=(0.0, 2.0, 0.0), gust_start=0.2,
                                        gust_duration=0.5))
    x0 = plant.extend_state(reference_state(ref, 0.0))
    res = hl.fly(plant, ctrl, x0, 1.0, control_rate=100, aero=aero)
    assert res.ok and res.x.shape == (101, 23)
    # the reported tension includes the drag: as the plant's monitor with those forces
    F = [aero.forces(t, x, 1.0) for t, x in zip(res.t, res.x)]
    held = res.u[np.maximum(np.arange(len(res.u)) - 1, 0)]
    expect = plant.monitor_values(res.t, res.x, held, forces=(np.array([f[0] for f in F]), np.array([f[1] for f in F])))
    # the tension's ~50 operations (R e3, p', the forces), condition 10 (m_B l |p'|^2 - f (p, R e3) cancels),
    # evaluated in the loop and here (measured: equal)
    tension_tol = roundoff(50, condition=10, scale=max(1.0, float(np.abs(expect[:, 0]).max())))
    np.testing.assert_allclose(res.tension, expect[:, 0], rtol=0, atol=tension_tol)


def test_bad_wind_arguments_are_refused():
    with pytest.raises(InvalidInputError, match="severity"):
        hl.Dryden(severity="extreme")
    with pytest.raises(InvalidInputError, match="altitude"):
        hl.Dryden(altitude=1.0).series()
    with pytest.raises(InvalidInputError, match="duration"):
        hl.Dryden(duration=1.0).velocity(2.0)
    with pytest.raises(InvalidInputError, match="aero must be"):
        hl.fly(hl.QuadLoad(), hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0)),
                    hl.paper_initial_state(), 0.1, control_rate=100, aero=hl.Wind())
