"""The cable that goes slack: SlackCableQuadLoad and simulate_slack."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from fuzzing import examples

import hierlin as hl
from hierlin.quadload.slack import SlackCableQuadLoad
from hierlin.sim.conditions import SampleAndHold
from hierlin.sim.sampled import run_sampled
from hierlin.sim.slack import EVENT_XTOL, SlackFallback, simulate_slack
from tolerances import EPS, FEW_OPS, loop_roundoff, rk4_bound, roundoff, run_roundoff

P = hl.QuadLoadParams()

#: The impulse's arithmetic: the unit direction (3 differences, a dot product, a root, 3
#: quotients), the speed along it (8), the impulse and the two velocity updates (15), the
#: momenta (9) and the kinetic energies (14): about 60 operations.
IMPULSE_OPS = 60


def _impulse_tols(speed_B, speed_L, j, w):
    """(momentum, energy, speed) bounds of an impulse j (N s) at a relative speed w along the
    cable between bodies at speeds up to speed_B, speed_L: roundoff(IMPULSE_OPS) of the size of
    the terms that cancel: the bodies' momenta and 2 j (kg m/s), the kinetic energies and j
    times the speeds (J), the relative speed and the change (1 + e) w <= 2 w (m/s)."""
    tol = roundoff(IMPULSE_OPS)
    return (tol * (P.m_B * speed_B + P.m_L * speed_L + 2 * j),
            tol * (0.5 * P.m_B * speed_B ** 2 + 0.5 * P.m_L * speed_L ** 2 + j * (speed_B + speed_L)),
            tol * (speed_B + speed_L + 2 * w))


def _state_impulse_tols(y, j, w, m_L=P.m_L):
    return _impulse_tols(float(np.linalg.norm(y[10:13])), float(np.linalg.norm(y[16:19])), j, w)


def _run_impulse_tols(r, tr):
    """:func:`_impulse_tols` of a transition of the run r, at the run's largest speeds."""
    return _impulse_tols(float(np.linalg.norm(r.y[:, 10:13], axis=1).max()),
                         float(np.linalg.norm(r.y[:, 16:19], axis=1).max()), tr.impulse, tr.v_along)


def _substeps(r):
    """The RK4 substeps of a slack-loop run r."""
    return int(round(r.t[-1] / r.settings["substep"]))


def _substep_roundoff(r):
    """The rounding of a slack-loop run where RK4 is exact (a ballistic phase, a free fall:
    quadratics in t): ~10 operations per entry and substep (the stages' x + c h k and the
    combination x + h/6 (k1 + 2 k2 + 2 k3 + k4)) over its substeps, entries up to max|y|."""
    return roundoff(10 * _substeps(r), scale=float(np.abs(r.y).max()))


def _slack_roundoff(r):
    """tolerances.loop_roundoff of a slack-loop run (the held loop's operations): the law once
    a period, four right-hand sides per substep."""
    n = max(len(r.t) - 1, 1)
    return loop_roundoff(n, 4 * _substeps(r), scale=max(1.0, float(np.abs(r.x).max())))


class Constant:
    """A constant input as controller and as fallback (open loop)."""

    reference = hl.Hover()

    def __init__(self, u):
        self.u = np.array(u, dtype=float)

    def control_unchecked(self, t, x):
        return self.u.copy()

    __call__ = control_unchecked

    def control(self, t, y, plant, reference):
        return self.u.copy()


def _free(q=(1, 0, 0, 0), W=(0, 0, 0), xB=(0, 0, 1), vB=(0, 0, 0), xL=(0, 0, 0.5), vL=(0, 0, 0)):
    return np.concatenate([q, W, xB, vB, xL, vL]).astype(float)


def _random_separating(rng, plant):
    """A free state at distance l, the bodies separating along the cable."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    xB = rng.normal(size=3)
    vB = rng.normal(size=3)
    vrel = rng.normal(size=3)
    vrel += (abs(vrel @ n) + 0.1) * n - (vrel @ n) * n  # a positive part along n
    return np.concatenate([q, rng.normal(size=3), xB, vB, xB + plant.params.l * n, vB + vrel])


# ---------------------------------------------------------------- the impulse
@pytest.mark.parametrize("e", [0.0, 0.3, 1.0])
def test_impulse_conserves_momentum_and_loses_the_predicted_energy(e):
    plant = SlackCableQuadLoad(restitution=e, capture_speed=0.0)
    rng = np.random.default_rng(17)
    for _ in range(200):
        y = _random_separating(rng, plant)
        w = plant.separation_rate(y)
        after, tr = plant.snap(y, 0.0)
        P0, P1 = plant.momentum(y), plant.momentum(after)
        tol_P, tol_E, tol_w = _state_impulse_tols(y, tr.impulse, w)
        assert np.linalg.norm(P1 - P0) <= tol_P
        assert tr.momentum_error() <= tol_P / np.linalg.norm(P0)
        mu = P.m_B * P.m_L / (P.m_B + P.m_L)
        predicted = 0.5 * mu * (1 - e * e) * w * w
        # tol: w two ways ((v, d) / |d| and (v, d / |d|)), squared: FEW_OPS relative
        assert tr.energy_predicted == pytest.approx(predicted, rel=FEW_OPS)
        lost = plant.kinetic_energy(y) - plant.kinetic_energy(after)
        assert abs(lost - predicted) <= tol_E
        assert abs(tr.energy_lost - predicted) <= tol_E
        if e == 1.0:
            assert abs(lost) <= tol_E
        # after it the bodies separate at -e w along the cable; nothing else changed
        assert plant.separation_rate(after) == pytest.approx(-e * w, abs=tol_w)
        np.testing.assert_array_equal(after[0:10], y[0:10])
        np.testing.assert_array_equal(after[13:16], y[13:16])
        assert tr.kind == ("taut" if e == 0 else "bounce")


@settings(max_examples=examples(300), deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), e=st.floats(0, 1), m_L=st.floats(0.01, 1.0))
def test_impulse_invariants_hold_for_any_state_mass_and_restitution(seed, e, m_L):
    plant = SlackCableQuadLoad(hl.QuadLoadParams(m_L=m_L), restitution=e, capture_speed=0.0)
    y = _random_separating(np.random.default_rng(seed), plant)
    after, tr = plant.snap(y)
    speeds = float(np.linalg.norm(y[10:13])), float(np.linalg.norm(y[16:19]))
    tol_P, tol_E, tol_w = _impulse_tols(speeds[0] * P.m_B / plant.params.m_B, speeds[1] * m_L / P.m_L,
                                        tr.impulse, tr.v_along)  # the momenta at this m_L
    assert tr.momentum_error() <= tol_P / np.linalg.norm(plant.momentum(y))
    assert abs(tr.energy_lost - tr.energy_predicted) <= tol_E
    assert tr.energy_lost >= -tol_E  # an impulse between the bodies never adds energy
    assert plant.separation_rate(after) == pytest.approx(-e * tr.v_along, abs=tol_w)


def test_snap_refuses_approaching_bodies():
    plant = SlackCableQuadLoad()
    y = _free(xL=(0, 0, 0), vL=(0, 0, 1.0))
    with pytest.raises(hl.InvalidInputError, match="approach"):
        plant.snap(y)


def test_conversions_round_trip():
    plant = SlackCableQuadLoad()
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = hl.hover_state(rng.normal(size=3))
        q = rng.normal(size=4)
        x[0:4] = q / np.linalg.norm(q)
        p = rng.normal(size=3)
        p /= np.linalg.norm(p)
        w = rng.normal(size=3)
        x[4:7], x[10:13], x[13:16], x[16:19] = rng.normal(size=3), rng.normal(size=3), p, w - (w @ p) * p
        y = plant.to_free(x)
        scale = max(1.0, float(np.abs(x).max()))  # tol: each a few operations on entries up to scale: FEW_OPS
        assert plant.separation(y) == pytest.approx(0.0, abs=FEW_OPS * scale)
        assert plant.separation_rate(y) == pytest.approx(0.0, abs=FEW_OPS * scale)
        np.testing.assert_allclose(plant.to_taut(y), x, rtol=0, atol=FEW_OPS * scale)


# ---------------------------------------------------------------- the slack phase
def test_ballistic_phase_against_the_closed_form():
    """Drone under constant thrust with its attitude fixed, load on a parabola: RK4 is exact on
    quadratics, so to rounding."""
    plant = SlackCableQuadLoad()
    f = 1.3 * P.m_B * P.g
    c = math.cos(0.1), math.sin(0.1)
    q = np.array([c[0], c[1] * 0.6, c[1] * 0.8, 0.0])  # tilted, Omega = 0, M = 0: R constant
    y0 = _free(q=q, xB=(0.1, -0.2, 1.0), vB=(0.3, 0.0, -0.2), xL=(0.0, 0.0, 0.4), vL=(0.4, -0.3, 0.8))
    u = Constant([f, 0, 0, 0])
    r = simulate_slack(plant, u, y0, 0.3, control_rate=100, fallback=u, free_start=True)
    assert r.status is hl.Status.COMPLETED and r.transitions == () and not r.taut.any() and r.fallback.all()
    t = r.t[:, None]
    Re3 = np.array(hl.quat_to_rot(*q))[:, 2]
    aB = f / P.m_B * Re3 - np.array([0, 0, P.g])
    aL = np.array([0, 0, -P.g])
    tol = _substep_roundoff(r)
    np.testing.assert_allclose(r.y[:, 7:10], y0[7:10] + y0[10:13] * t + 0.5 * aB * t * t, rtol=0, atol=tol)
    np.testing.assert_allclose(r.y[:, 10:13], y0[10:13] + aB * t, rtol=0, atol=tol)
    np.testing.assert_allclose(r.y[:, 13:16], y0[13:16] + y0[16:19] * t + 0.5 * aL * t * t, rtol=0, atol=tol)
    np.testing.assert_allclose(r.y[:, 16:19], y0[16:19] + aL * t, rtol=0, atol=tol)
    # Omega = 0, M = 0: q' = 0 exactly; only a normalization rounds (FEW_OPS)
    np.testing.assert_allclose(r.y[:, 0:4], np.broadcast_to(q, (len(r.t), 4)), rtol=0, atol=FEW_OPS)
    assert (np.linalg.norm(r.y[:, 13:16] - r.y[:, 7:10], axis=1) < P.l).all()


def _snap_episode(e, **kw):
    """Slack start, the load thrown down and sideways; the drone's own weight held: the cable
    snaps taut at about 0.216 s."""
    plant = SlackCableQuadLoad(restitution=e)
    u = Constant([P.m_B * P.g, 0, 0, 0])
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.5), vL=(1.5, 0.3, -1.0))
    return plant, y0, simulate_slack(plant, u, y0, 1.5, control_rate=1000, fallback=u, free_start=True, **kw)


@pytest.mark.parametrize("e", [0.0, 0.5, 1.0])
def test_each_impulse_of_a_run_is_bookkept(e):
    plant, _, r = _snap_episode(e, max_substep=1e-3)
    assert r.status is hl.Status.COMPLETED
    snaps = [tr for tr in r.transitions if tr.kind in ("taut", "bounce")]
    assert snaps and snaps[0].kind == ("taut" if e == 0 else "bounce")
    assert snaps[0].t == pytest.approx(0.2157, abs=2e-4) and snaps[0].v_along > 3
    tols = []
    for tr in snaps:
        tol_P, tol_E, _ = _run_impulse_tols(r, tr)
        tols.append(tol_P / np.linalg.norm(tr.momentum_before))
        assert tr.momentum_error() <= tols[-1]
        assert abs(tr.energy_lost - tr.energy_predicted) <= tol_E
        if tr.restitution == 1.0:
            assert abs(tr.energy_lost) <= tol_E
    table = r.transition_table()
    assert list(table["kind"]) == [tr.kind for tr in r.transitions]
    assert (table["momentum_error"][table["kind"] != "slack"].to_numpy() <= tols).all()
    assert (table["momentum_error"][table["kind"] == "slack"] == 0).all()


def test_the_located_event_puts_the_load_at_cable_length():
    plant, _, r = _snap_episode(0.0, max_substep=1e-3)
    tr = r.transitions[0]
    # the same run with ten times finer substeps finds the same instant
    _, _, fine = _snap_episode(0.0, max_substep=1e-4)
    # up to the snap RK4 is exact (the drone at rest, the load ballistic): Brent's xtol and rtol (the
    # loop's) and the distance's rounding over the substeps, over the speed it closes at
    event_tol = 2 * EVENT_XTOL * 1e-3 + 8 * EPS * tr.t + _substep_roundoff(r) / tr.v_along
    assert fine.transitions[0].t == pytest.approx(tr.t, abs=event_tol)
    # the distance never exceeds l, and stays at l once taut: |x_L - x_B| = l |p|, |p| = 1 to the rounding
    # of the substeps (RK4's own change of |p| is (|omega| h)^6 / 144 a substep)
    d = np.linalg.norm(r.y[:, 13:16] - r.y[:, 7:10], axis=1)
    assert d.max() <= P.l * (1 + roundoff(10 * _substeps(r)))
    np.testing.assert_allclose(d[r.t > tr.t], P.l, rtol=roundoff(10 * _substeps(r)))


def test_tension_reaching_zero_inside_a_substep_is_located():
    """A taut start, the drone pitching at 10 rad/s with constant thrust: the tension reaches zero
    inside a substep; the instant does not depend on the substep (located by root finding)."""
    plant = SlackCableQuadLoad()
    x0 = hl.paper_initial_state()
    x0[5] = 10.0
    u = Constant([P.m_total * P.g, 0, 0, 0])
    times = []
    for h in (1e-3, 1e-4):
        r = simulate_slack(plant, u, x0, 0.8, control_rate=50, max_substep=h, fallback=u)
        slack = [tr for tr in r.transitions if tr.kind == "slack"]
        assert slack and r.status is hl.Status.COMPLETED
        times.append(slack[0].t)
    # the fastest motion is the drone's rotation at w = 10 rad/s: q^(5) = (w / 2)^5 q, so RK4's error at
    # h = 1 ms over 0.8 s, over the rate w / 2 at which q moves the instant (measured: 3.9e-12 s)
    w = 10.0
    assert times[0] == pytest.approx(times[1], abs=rk4_bound(1e-3, 0.8, (w / 2) ** 5) / (w / 2))
    assert (times[0] * 50) % 1 > 1e-3  # between control instants
    # the tension along the run before it stays positive and reaches zero there
    pre = r.t < times[1]
    assert (np.array([plant.tension(x, u.u) for x in r.x[pre]]) > 0).all()


# ---------------------------------------------------------------- the taut run is QuadLoad's
def test_a_taut_run_is_quadloads_exactly():
    ref = hl.Saddle(period=7.0)
    ctrl = hl.HierarchicalController(hl.QuadLoad(), ref)
    x0 = hl.paper_initial_state()
    r = simulate_slack(SlackCableQuadLoad(), ctrl, x0, 2.0, control_rate=100)
    T, X, U, status, *_ = run_sampled(hl.QuadLoad(), ctrl, x0, 2.0, SampleAndHold(control_rate=100),
                                      norm_tol=1e-6, singular_margin=1e-6, python_hold=True)
    assert status is r.status is hl.Status.COMPLETED and r.transitions == () and r.taut.all()
    np.testing.assert_array_equal(r.t, T)
    np.testing.assert_array_equal(r.x, X)
    np.testing.assert_array_equal(r.u, U)
    s = hl.fly(hl.QuadLoad(), ctrl, x0, 2.0, control_rate=100)  # the default (compiled) path
    np.testing.assert_array_equal(r.x, s.x)


# ---------------------------------------------------------------- the episode: a drop faster than g
def test_a_drop_faster_than_g_is_flown_by_the_fallback_with_the_cable_taut():
    """Step down 2 m in 1.2 s: the reference asks for 1.9 g downward; the law's thrust goes
    negative, so the fallback flies those periods; its positive thrust (m_B g / 2) keeps the cable
    taut (T = m_L f / (m_B + m_L) > 0: the mode is decided by the input applied), so there is no
    slack episode (there were 58 one-substep ones when the mode read the law's thrust); the law
    takes over again and the error returns under 2 cm."""
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -2.0), t0=1.0, duration=1.2)
    assert ref.derivatives(np.linspace(1, 2.2, 1201), 2)[:, 2, 2].min() < -1.8 * P.g
    plant = SlackCableQuadLoad()
    ctrl = hl.HierarchicalController(plant, ref)
    r = hl.fly(plant, ctrl, hl.paper_initial_state(), 8.0, control_rate=200)
    assert isinstance(r, hl.SlackResult) and r.status is hl.Status.COMPLETED, r.message
    assert r.transitions == () and r.taut.all() and r.slack_time() == 0
    k = np.flatnonzero(r.fallback)
    assert len(k) == 58 and r.t[k[0]] == pytest.approx(1.28) and r.t[k[-1]] == pytest.approx(1.565)
    for i in k:  # the fallback's thrust pulls the cable
        assert r.u[i, 0] == pytest.approx(0.5 * P.m_B * P.g)
        # tol: the vertical descent keeps p = -R e3, omega = 0 exactly: a few operations, FEW_OPS relative
        assert plant.tension(r.x[i], r.u[i]) == pytest.approx(P.m_L * r.u[i, 0] / P.m_total, rel=FEW_OPS)
    err = r.load_error(ref)
    assert err.max() > 0.5  # it did lose the reference
    assert err[r.t >= 7.0].max() < 0.02
    assert not r.fallback[r.t >= 3.0].any()


def test_a_zero_tension_free_fall_stays_taut():
    """The thrust cut with a level drone (at rest, and climbing at 5 m/s): both bodies fall at g
    and the taut tension is 0 to rounding, where the taut and the free motions coincide. The cable
    stays taut with T = 0 (no transition; it went slack and snapped at rounding speeds before),
    and the fall is the closed form's."""
    plant = SlackCableQuadLoad()
    cut = Constant([0, 0, 0, 0])
    for v in (0.0, 5.0):
        x0 = hl.paper_initial_state()
        x0[12] = v
        r = simulate_slack(plant, cut, x0, 1.0, control_rate=200, fallback=cut, max_error=float("inf"))
        assert r.status is hl.Status.COMPLETED and r.transitions == () and r.taut.all() and r.fallback.all()
        z = v * r.t - 0.5 * P.g * r.t ** 2
        np.testing.assert_allclose(r.y[:, 15], z, rtol=0, atol=_substep_roundoff(r))  # RK4 exact on the fall
        np.testing.assert_allclose(r.y[:, 9], z + P.l, rtol=0, atol=_substep_roundoff(r))
        # tol: not a bound: 1e-9 is TENSION_RTOL's value; approx's default rel 1e-6 over its two products
        assert r.settings["tension_tol"] == pytest.approx(1e-9 * P.m_L * P.g)
    # a swinging load in the same free fall keeps the cable taut by its centripetal pull (T > 0)
    x0 = hl.paper_initial_state()
    x0[16] = 1.0  # omega about e1: the load swings
    r = simulate_slack(plant, cut, x0, 0.5, control_rate=200, fallback=cut, max_error=float("inf"))
    assert r.transitions == () and r.taut.all()
    assert min(plant.tension(x, cut.u) for x in r.x) > 0.01


def test_the_rounding_band_keeps_a_zero_tension_taut_and_a_push_goes_slack_once():
    """The band: a tension of -1e-12 N (a thrust of -3e-12 N, level drone, at rest) is a taut
    cable with T = 0 to rounding; -1e-8 N is below the band: slack at the start, one episode
    (the drone accelerates away from the cable's length towards the load, nothing snaps)."""
    plant = SlackCableQuadLoad()
    x0 = hl.paper_initial_state()
    for f, slack in ((-3e-12, False), (-3e-8, True)):
        u = Constant([f, 0, 0, 0])
        # tol: at eq. (18) p = -R e3 and omega = 0 exactly: T = m_L f / m_total in a few operations, FEW_OPS relative
        assert plant.tension(x0, u.u) == pytest.approx(P.m_L * f / P.m_total, rel=FEW_OPS)
        r = simulate_slack(plant, u, x0, 0.5, control_rate=100, fallback=u, max_error=float("inf"))
        assert r.status is hl.Status.COMPLETED
        assert [tr.kind for tr in r.transitions] == (["slack"] if slack else [])
        assert r.taut[1:].any() != slack


def test_a_tension_leaving_the_band_inside_a_substep_is_located():
    """Free fall with the thrust cut (T = 0 at the start, inside the band), then a (1 - cos) gust
    pushing the drone down from t = 12.3 ms: the tension leaves the band inside a substep; the
    event is located where it crosses -tension_tol, the same instant with 1 ms and 0.1 ms
    substeps, and the run goes on slack."""
    from hierlin.sim.conditions import Disturbance
    plant = SlackCableQuadLoad()
    cut = Constant([0, 0, 0, 0])
    gust = Disturbance(gust_drone=(0.0, 0.0, -0.05), gust_start=0.0123, gust_duration=0.2)
    times = []
    for h in (1e-3, 1e-4):
        r = simulate_slack(plant, cut, hl.paper_initial_state(), 0.1, control_rate=100, max_substep=h, fallback=cut,
                           disturbance=gust, max_error=float("inf"))
        assert r.status is hl.Status.COMPLETED, r.message
        assert [tr.kind for tr in r.transitions] == ["slack"]
        times.append(r.transitions[0].t)
    # tol: RK4 is exact on the free fall before the gust and its error over the 1.6e-5 s of gust before the
    # crossing is ~(1.6e-5)^5 |x^(5)|: the tension's rounding, roundoff(50, scale=m_L g) = 1.5e-14 N, over its
    # rate there (the force grows as 12.3 (t - t0)^2 N, m_L / m_total of it: 1.3e-4 N/s) is 1.2e-10 s; 1e-9 looser
    assert times[0] == pytest.approx(times[1], abs=1e-9)
    assert 0.0123 < times[0] < 0.014 and (times[0] * 1e3) % 1 > 1e-3  # after the gust begins, inside a substep
    assert not r.taut[r.t > times[0]].any()


def _climb_and_stop(aero, t_end=10.0):
    """Climb 4 m in 1 s (up to 11.7 m/s), then stop (the reference asks for 5.4 g downward)."""
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, 4.0), t0=0.5, duration=1.0)
    plant = SlackCableQuadLoad()
    r = hl.fly(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), t_end, control_rate=200,
                    aero=aero)
    return plant, ref, r


def _shaded_periods(ax, r):
    """The instants k whose control period [t_k, t_k + dt] the figure's axes ``ax`` shades: each
    span (one per stretch of fallback periods) cut into the periods it covers."""
    dt = 1.0 / float(r.settings["control_rate_hz"])
    inv = ax.transData.inverted()
    ks = []
    for patch in ax.patches:
        ext = patch.get_window_extent(ax.figure.canvas.get_renderer())
        (x0, _), (x1, _) = inv.transform([[ext.x0, ext.y0], [ext.x1, ext.y1]])
        k0 = int(np.argmin(np.abs(r.t - x0)))
        assert abs(r.t[k0] - x0) <= 1e-3 * dt  # a span starts at a control instant (to display rounding)
        ks.extend(range(k0, k0 + round((x1 - x0) / dt)))
    return ks


def test_a_fast_climb_and_a_sudden_stop_goes_slack_once_and_snaps_taut():
    """A physically unambiguous slack episode, through hl.simulate: at the stop the law asks for a
    negative thrust and the fallback flies; its thrust is positive, but the drone's drag at
    10.8 m/s (C_d A = 0.03 m^2, about its rotor disks) decelerates it faster than the load (the
    load's drag per mass is a quarter of the drone's): the tension with the input applied is
    -0.137 N (+0.51 N without the drag), the cable goes slack, the load rises towards the drone
    (the distance down to 0.815 m), the two meet the cable's length again at 1.906 s and the cable
    snaps taut at 1.19 m/s; the law resumes and brings the load to the top (under 2 cm after 8 s).
    Without drag a positive thrust keeps the cable taut (no transition)."""
    from hierlin.sim.sampled import total_forces
    aero = hl.Aerodynamics(drone_cda=0.03)
    plant, ref, r = _climb_and_stop(aero)
    assert isinstance(r, hl.SlackResult) and r.status is hl.Status.COMPLETED, r.message
    assert [tr.kind for tr in r.transitions] == ["slack", "taut"]
    slack, snap = r.transitions
    assert slack.t == pytest.approx(1.015, abs=FEW_OPS)  # at a control instant (k / rate), the fallback's input
    assert snap.t == pytest.approx(1.9058, abs=1e-3) and snap.v_along == pytest.approx(1.185, abs=0.01)
    tol_P, tol_E, _ = _run_impulse_tols(r, snap)
    assert snap.momentum_error() <= tol_P / np.linalg.norm(snap.momentum_before)
    assert abs(snap.energy_lost - snap.energy_predicted) <= tol_E
    i = int(np.flatnonzero(np.isclose(r.t, slack.t))[0])
    assert r.fallback[i] and r.u[i, 0] > 1.0  # a positive thrust, applied
    x, u = r.x[i], r.u[i]
    T = plant.monitor_values(r.t[i], x, u, forces=total_forces(None, aero, plant, r.t[i], x))[0]
    assert T < -0.1 and plant.tension(x, u) > 0.4  # the drag slackens it, not a rounding
    d = np.linalg.norm(r.y[:, 13:16] - r.y[:, 7:10], axis=1)
    assert d.min() < 0.82 and (d[~r.taut] < P.l).all() and not r.taut[(r.t > 1.02) & (r.t < 1.9)].any()
    err = r.load_error(ref)
    assert err.max() > 3.0 and err[r.t >= 8.0].max() < 0.02
    fig = r.plot(ref)
    assert "went slack once, snapped taut once" in fig._suptitle.get_text()
    assert _shaded_periods(fig.axes[0], r) == list(np.flatnonzero(r.fallback[:-1]))
    marks = [ln for ln in fig.axes[1].get_lines() if ln.get_label() == "snap"]
    assert len(marks) == 1 and marks[0].get_xdata()[0] == pytest.approx(snap.t)
    assert fig.axes[1].get_ylim()[0] < d.min() and fig.axes[1].get_ylim()[1] > P.l
    import matplotlib.pyplot as plt
    plt.close(fig)
    _, _, still = _climb_and_stop(None, t_end=3.0)  # past the stop (1.5 s) and the drag run's snap (1.9 s)
    assert still.status is hl.Status.COMPLETED and still.transitions == () and still.fallback.any()


def test_recapture_after_a_slack_start():
    """Slack start, load thrown straight up: the fallback holds the drone until the snap (at
    0.37 s, 2.6 m/s); the law then brings the load back to hover. (A horizontal offset at the
    snap makes the paper's slow layer-2 chain wander metres away first: docs/slack.md.)"""
    plant = SlackCableQuadLoad()
    ref = hl.Hover()
    ctrl = hl.HierarchicalController(plant, ref)
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.3), vL=(0, 0, 1.0))
    r = simulate_slack(plant, ctrl, y0, 10.0, control_rate=200, free_start=True)
    assert r.status is hl.Status.COMPLETED, r.message
    assert [tr.kind for tr in r.transitions] == ["taut"] and r.transitions[0].v_along > 2.5
    assert r.fallback[0] and not r.taut[0] and r.taut[r.t > 0.37].all()
    assert r.slack_time() == pytest.approx(r.transitions[0].t)
    err = r.load_error(ref)
    assert err.max() > 0.3 and err[r.t >= 6.0].max() < 0.01


def test_bounces_decay_until_the_cable_is_captured():
    """e = 0.3: the load bounces on the cable, each bounce at 0.3 of the last speed, until a
    bounce slower than g * substep is captured; then the law resumes. With e = 1 it never ends
    and the fallback flies on."""
    ref = hl.Hover()
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.3), vL=(0, 0, 1.0))
    plant = SlackCableQuadLoad(restitution=0.3)
    r = simulate_slack(plant, hl.HierarchicalController(plant, ref), y0, 8.0, control_rate=200, free_start=True)
    kinds = [tr.kind for tr in r.transitions]
    assert r.status is hl.Status.COMPLETED and kinds[:-1] == ["bounce"] * (len(kinds) - 1) and kinds[-1] == "taut"
    w = [tr.v_along for tr in r.transitions]
    assert all(b < a for a, b in zip(w, w[1:]))
    assert 0.3 * w[-1] < P.g * 1e-3 <= 0.3 * w[-2]  # captured: the first bounce slower than g * substep
    assert r.settings["capture_speed"] == pytest.approx(P.g * 1e-3)
    assert r.taut[r.t > r.transitions[-1].t].all() and r.load_error(ref)[r.t >= 7].max() < 0.01
    elastic = SlackCableQuadLoad(restitution=1.0)
    r1 = simulate_slack(elastic, hl.HierarchicalController(elastic, ref), y0, 3.0, control_rate=200, free_start=True)
    assert {tr.kind for tr in r1.transitions} == {"bounce"} and r1.fallback.all()
    assert all(abs(tr.energy_lost) <= _run_impulse_tols(r1, tr)[1] for tr in r1.transitions)


# ---------------------------------------------------------------- refusals
def test_bad_inputs_are_refused_naming_the_fix():
    with pytest.raises(hl.InvalidInputError, match="restitution"):
        SlackCableQuadLoad(restitution=1.5)
    with pytest.raises(hl.InvalidInputError, match="capture_speed"):
        SlackCableQuadLoad(capture_speed=-1)
    with pytest.raises(hl.InvalidInputError, match="descent"):
        SlackFallback(descent=1.0)
    plant = SlackCableQuadLoad()
    ctrl = hl.HierarchicalController(plant, hl.Hover())
    with pytest.raises(hl.InvalidInputError, match="simulate_slack.*t_eval"):
        hl.fly(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100, t_eval=[0, 0.5])
    with pytest.raises(hl.InvalidInputError, match="control_rate"):
        hl.simulate(plant, ctrl, hl.paper_initial_state(), 1.0)
    with pytest.raises(hl.InvalidInputError, match="fallback"):
        simulate_slack(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100, fallback=3)
    with pytest.raises(hl.InvalidInputError, match="slack"):
        simulate_slack(plant, ctrl, _free(xL=(0, 0, -0.5)), 1.0, control_rate=100, free_start=True)
    with pytest.raises(hl.InvalidInputError, match="SlackCableQuadLoad"):
        simulate_slack(hl.QuadLoad(), ctrl, hl.paper_initial_state(), 1.0, control_rate=100)


# ---------------------------------------------------------------- MuJoCo's tendon cable
def test_against_a_mujoco_tendon_cable():
    """The slack-and-snap episode in MuJoCo (two free bodies, a length-limited tendon). Its limit
    is a critically damped spring-damper of time constant tau that lets go when its pull returns
    to zero, at 2 tau, with the bodies approaching at e^-2 w: a restitution of e^-2 whatever tau.
    Against the impulse with e = e^-2, the load's path differs only while the soft impulse is
    spread over ~2 tau: by at most w tau (w the snap's speed), and linearly in tau."""
    mujoco = pytest.importorskip("mujoco")  # noqa: F841 - the extra is installed in the project's venv
    from hierlin.sim.mujoco_tendon import MujocoTendonPlant

    e = math.exp(-2.0)
    plant, y0, r = _snap_episode(e, max_substep=1e-4)
    assert r.status is hl.Status.COMPLETED and r.transitions[0].kind == "bounce"
    w = r.transitions[0].v_along
    u = np.array([P.m_B * P.g, 0, 0, 0])
    errs = {}
    for tau in (2e-3, 5e-4):
        mj = MujocoTendonPlant(P, timestep=1e-4, timeconst=tau)
        mj.reset(y0)
        Y = [mj.state()]
        for _ in range(len(r.t) - 1):
            mj.step(u, 10)
            Y.append(mj.state())
        Y = np.array(Y)
        err = np.linalg.norm(Y[:, 13:16] - r.y[:, 13:16], axis=1)
        errs[tau] = err.max()
        assert err.max() <= w * tau
        # the same momentum: the tendon's pull is equal and opposite too
        dP = P.m_B * (Y[-1, 10:13] - r.y[-1, 10:13]) + P.m_L * (Y[-1, 16:19] - r.y[-1, 16:19])
        # the momentum's change is the weight's, exactly, in both (thrust m_B g on the drone); the rounding of
        # MuJoCo's 10 steps a sample (~10 operations on each velocity) and of ours, on momenta up to m_total |v|
        n_ops = 10 * (10 * (len(r.t) - 1) + 4 * _substeps(r))
        assert np.linalg.norm(dP) < roundoff(n_ops, scale=P.m_total * np.abs(Y[:, 10:19]).max())
    assert errs[2e-3] / errs[5e-4] > 3  # linear in tau: the difference is the constraint's softness


def test_a_snap_against_a_pulling_input_leaves_the_cable_slack():
    """e = 0, but the held input drives the drone down faster than the load falls: after the
    impulse the tension would be negative, so the cable is slack again at once (two records at
    one instant), and the run goes on."""
    plant = SlackCableQuadLoad()
    u = Constant([-0.5, 0, 0, 0])
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.5), vL=(0, 0, -3.0))
    r = simulate_slack(plant, u, y0, 0.4, control_rate=100, fallback=u, free_start=True)
    assert r.status is hl.Status.COMPLETED
    first, second = r.transitions[0], r.transitions[1]
    assert (first.kind, second.kind) == ("taut", "slack") and first.t == second.t
    assert first.impulse > 0 and second.momentum_before == first.momentum_after
    assert not r.taut.any()


class Refusing(Constant):
    def control_unchecked(self, t, x):
        if t >= 0.05:
            raise hl.SingularStateError("refused", which="det_beta2")
        return self.u.copy()


def test_a_refusing_law_ends_the_run_with_its_status_and_throw_raises():
    plant = SlackCableQuadLoad()
    ctrl = Refusing([P.m_total * P.g, 0, 0, 0])
    r = simulate_slack(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100)
    assert r.status is hl.Status.SINGULAR_DECOUPLING and r.t_stop == pytest.approx(0.05)
    assert r.t[-1] == pytest.approx(0.05) and len(r.t) == len(r.x) == len(r.u) == len(r.y)
    with pytest.raises(hl.SimulationError) as info:
        simulate_slack(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100, throw=True)
    assert info.value.result.status is hl.Status.SINGULAR_DECOUPLING


def test_the_figure_shows_the_run():
    plant = SlackCableQuadLoad()
    ref = hl.Hover()
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.3), vL=(0, 0, 1.0))
    r = simulate_slack(plant, hl.HierarchicalController(plant, ref), y0, 1.0, control_rate=100, free_start=True)
    fig = r.plot(ref)
    axes = fig.axes
    assert [a.get_ylabel() for a in axes] == ["altitude (m)", "distance (m)", "f (N)", "error (m)"]
    z_L = axes[0].get_lines()[0]
    np.testing.assert_array_equal(z_L.get_ydata(), r.y[:, 15])
    d = axes[1].get_lines()[0].get_ydata()
    assert d[0] == pytest.approx(0.7) and d.max() <= P.l * (1 + roundoff(10 * _substeps(r)))  # l |p|, as above
    snap_marks = [ln for ln in axes[1].get_lines() if ln.get_label() == "snap"]
    assert len(snap_marks) == 1 and snap_marks[0].get_xdata()[0] == pytest.approx(r.transitions[0].t)
    assert _shaded_periods(axes[0], r) == list(np.flatnonzero(r.fallback[:-1]))  # the fallback's periods shaded
    assert "went slack 0 times, snapped taut once" in fig._suptitle.get_text()
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_a_diverging_run_ends_with_a_solver_failure():
    plant = SlackCableQuadLoad()
    r = simulate_slack(plant, Constant([1e300, 1e300, 0, 0]), hl.paper_initial_state(), 1.0, control_rate=100)
    assert r.status is hl.Status.SOLVER_FAILURE and "non-finite" in r.message and r.t_stop < 0.05


def test_a_fallback_of_the_wrong_shape_is_refused():
    class Short(Constant):
        def control(self, t, y, plant, reference):
            return np.zeros(3)

    plant = SlackCableQuadLoad()
    with pytest.raises(hl.InvalidInputError, match=r"fallback's input.*\(4,\).*Short\.control"):
        simulate_slack(plant, Constant([0, 0, 0, 0]), _free(), 0.1, control_rate=100, fallback=Short([0] * 4),
                       free_start=True)


def test_the_plant_satisfies_the_plant_contract_and_is_quadload_when_taut():
    from hierlin.control.protocols import Plant, satisfies
    plant = SlackCableQuadLoad()
    assert satisfies(plant, Plant) == [] and isinstance(plant, hl.QuadLoad)
    rng = np.random.default_rng(5)
    x = hl.hover_state(rng.normal(size=3))
    x[16:19] = (0.3, -0.2, 0.0)
    u = np.array([3.0, 0.01, -0.02, 0.003])
    np.testing.assert_array_equal(plant.dynamics(x, u), hl.QuadLoad().dynamics(x, u))
    assert plant.tension(x, u) == hl.QuadLoad().tension(x, u)
    # the free dynamics at a taut state with zero tension agree with the taut ones (no jump)
    y = plant.to_free(x)
    f0 = float(P.m_B * P.l * (np.cross(x[16:19], x[13:16]) ** 2).sum() / (x[13:16] @ np.array(hl.quat_to_rot(*x[0:4]))[:, 2]))
    u0 = np.array([f0, 0.01, -0.02, 0.003])
    # tol: the two terms m_L m_B l |p'|^2 / m_total that cancel, a few operations each: FEW_OPS of them
    assert abs(plant.tension(x, u0)) <= FEW_OPS * P.m_L * P.m_B * P.l * abs(f0) / P.m_total
    xd, yd = plant.dynamics(x, u0), plant.free_dynamics(y, u0)
    # tol: the load's acceleration: -g e3 both, the taut one after ~20 operations: roundoff(20, scale=g)
    np.testing.assert_allclose(yd[16:19], xd[10:13], atol=roundoff(20, scale=P.g))
    # tol: the same rigid body's ~20 operations, rates up to max|x'|: roundoff(20, scale=max|x'|)
    np.testing.assert_allclose(yd[0:7], xd[0:7], atol=roundoff(20, scale=np.abs(xd[0:7]).max()))


# ---------------------------------------------------------------- the flight conditions (issue 17 item 3)
def _conditions(**over):
    """Every condition of the held loop at once; the moment limit binds on the saddle's start."""
    from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
    c = dict(delay=0.02, limits=ActuatorLimits(f_max=3.0 * P.m_total * P.g, M_max=(1e-3, 1e-3, 1e-3)),
             noise=MeasurementNoise(position=1e-3, velocity=1e-3, attitude=1e-4, rate=1e-3, cable=1e-4,
                                    cable_rate=1e-3, seed=3),
             disturbance=Disturbance(load=(0.05, 0.0, 0.0), random_drone=0.02, seed=4),
             aero=hl.Aerodynamics(wind=hl.Wind(mean=(1.0, 0.5, 0.0))))
    c.update(over)
    return c


@pytest.mark.parametrize("aero", [False, True])
def test_a_taut_run_under_every_condition_is_the_held_loops_bit_for_bit(aero):
    """Delay, limits, noise, disturbance (and aero): a run that stays taut takes the held loop's
    steps exactly — the same right-hand side (sampled.held_rhs), the same RK4 substeps at the same
    times (hold_interval), the same generator calls for the noise (one 19-vector per instant), the
    same limits after the law — so its samples are equal, not only close."""
    ref = hl.Saddle(period=7.0)
    ctrl = hl.HierarchicalController(hl.QuadLoad(), ref)
    x0 = hl.paper_initial_state()
    c = _conditions() if aero else _conditions(aero=None)
    r = simulate_slack(SlackCableQuadLoad(), ctrl, x0, 2.0, control_rate=100, **c)
    assert r.status is hl.Status.COMPLETED and r.transitions == () and r.taut.all() and not r.fallback.any()
    assert (np.abs(r.u[:, 1:3]) == 1e-3).any()  # the moment limit did bind
    T, X, U, status, *_ = run_sampled(hl.QuadLoad(), ctrl, x0, 2.0, SampleAndHold(control_rate=100, **c),
                                      norm_tol=1e-6, singular_margin=1e-6, python_hold=True)
    assert status is hl.Status.COMPLETED
    np.testing.assert_array_equal(r.t, T)
    np.testing.assert_array_equal(r.x, X)
    np.testing.assert_array_equal(r.u, U)
    s = hl.fly(hl.QuadLoad(), ctrl, x0, 2.0, control_rate=100, **c)  # whichever loop simulate picks
    np.testing.assert_allclose(r.x, s.x, rtol=0, atol=run_roundoff(s))  # the C flight's operations, rounded otherwise
    # hl.simulate routes the same conditions to simulate_slack (sampling= or the shorthand): the
    # same steps, so a shorter run is the first instants of r bit for bit
    for routed in (hl.fly(SlackCableQuadLoad(), ctrl, x0, 0.5, control_rate=100, **c),
                   hl.simulate(SlackCableQuadLoad(), ctrl, x0, 0.5, sampling=SampleAndHold(control_rate=100, **c))):
        assert isinstance(routed, hl.SlackResult) and routed.t.size == 51
        np.testing.assert_array_equal(routed.x, r.x[:51])
    assert r.settings["delay"] == 0.02 and r.settings["noise"] == repr(c["noise"])


def test_the_conditions_change_the_run_and_the_seed_reproduces_it():
    ref = hl.Saddle(period=7.0)
    ctrl = hl.HierarchicalController(hl.QuadLoad(), ref)
    x0 = hl.paper_initial_state()
    from hierlin.sim.conditions import ActuatorLimits, MeasurementNoise
    base = simulate_slack(SlackCableQuadLoad(), ctrl, x0, 1.0, control_rate=100)
    runs = {name: simulate_slack(SlackCableQuadLoad(), ctrl, x0, 1.0, control_rate=100, **{name: v})
            for name, v in _conditions(limits=ActuatorLimits(M_max=(1e-4, 1e-4, 1e-4))).items()}
    for name, r in runs.items():
        assert r.status is hl.Status.COMPLETED
        assert np.abs(r.x[-1] - base.x[-1]).max() > _slack_roundoff(base), name  # each acts, above rounding
    again = simulate_slack(SlackCableQuadLoad(), ctrl, x0, 1.0, control_rate=100, noise=_conditions()["noise"])
    np.testing.assert_array_equal(again.x, runs["noise"].x)
    other = simulate_slack(SlackCableQuadLoad(), ctrl, x0, 1.0, control_rate=100,
                           noise=MeasurementNoise(position=1e-3, velocity=1e-3, attitude=1e-4, rate=1e-3, cable=1e-4,
                                                  cable_rate=1e-3, seed=4))
    assert np.abs(other.x[-1] - runs["noise"].x[-1]).max() > _slack_roundoff(base)


class Recording(Constant):
    """A constant input that records what it is shown, as controller and as fallback."""

    def __init__(self, u):
        super().__init__(u)
        self.seen_x, self.seen_y = [], []

    def control_unchecked(self, t, x):
        self.seen_x.append((t, np.array(x)))
        return self.u.copy()

    def control(self, t, y, plant, reference):
        self.seen_y.append((t, np.array(y)))
        return self.u.copy()


def test_the_fallback_sees_the_delayed_noisy_measurement():
    """Slack start: the fallback is shown the free state three periods back (30 ms at 100 Hz);
    with noise, the noisy taut coordinates of that state with its distance and its rate exact."""
    from hierlin.sim.conditions import MeasurementNoise
    plant = SlackCableQuadLoad()
    y0 = _free(xB=(0, 0, 1.0), xL=(0.1, 0, 0.3), vL=(0.2, 0, 1.0))
    rec = Recording([P.m_B * P.g, 0, 0, 0])
    r = simulate_slack(plant, rec, y0, 0.3, control_rate=100, delay=0.03, fallback=rec, free_start=True)
    assert r.status is hl.Status.COMPLETED and not r.taut.any() and len(rec.seen_y) == len(r.t) - 1
    for k, (t, y) in enumerate(rec.seen_y):
        assert t == pytest.approx(r.t[k])
        np.testing.assert_array_equal(y, r.y[max(0, k - 3)])
    noise = MeasurementNoise(position=0.01, velocity=0.01, cable=0.01, seed=1)
    rec = Recording([P.m_B * P.g, 0, 0, 0])
    r = simulate_slack(plant, rec, y0, 0.3, control_rate=100, delay=0.03, noise=noise, fallback=rec, free_start=True)
    rng = np.random.default_rng(1)  # the held loop's draws, one per instant
    for k, (t, y) in enumerate(rec.seen_y):
        truth = r.y[max(0, k - 3)]
        xm = plant.project(plant.to_taut(truth) + noise.std() * rng.normal(size=19))
        tol = FEW_OPS * max(1.0, float(np.abs(y).max()))  # tol: a few operations on entries up to max|y|
        np.testing.assert_allclose(y[13:16], xm[7:10], rtol=0, atol=tol)  # the load's position: noisy
        assert 1e-4 < np.linalg.norm(y[13:16] - truth[13:16]) < 0.1
        d, dt_ = y[13:16] - y[7:10], truth[13:16] - truth[7:10]
        assert np.linalg.norm(d) == pytest.approx(np.linalg.norm(dt_), abs=tol)  # the distance exact
        assert plant.separation_rate(y) == pytest.approx(plant.separation_rate(truth), abs=tol)  # its rate exact
        np.testing.assert_allclose(d / np.linalg.norm(d), xm[13:16], rtol=0, atol=tol)  # the noisy direction


def test_the_limits_bound_the_law_and_the_fallback():
    from hierlin.sim.conditions import ActuatorLimits
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -2.0), t0=1.0, duration=1.2)
    plant = SlackCableQuadLoad()
    hover = P.m_total * P.g
    free = simulate_slack(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), 3.0,
                          control_rate=200)
    lim = ActuatorLimits(f_max=2 * hover, M_max=(1e-3, 1e-3, 1e-3))
    r = simulate_slack(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), 3.0,
                       control_rate=200, limits=lim)
    assert free.u[:, 0].max() > 2.5 * hover  # the law asks for more than the limit
    assert r.u[:, 0].max() == 2 * hover and np.abs(r.u[:, 1:]).max() <= 1e-3
    assert r.fallback.any() and np.abs(r.u[r.fallback, 1:]).max() <= 1e-3  # the fallback's moments too
    # a fallback asking for more thrust than f_max gets f_max
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.5))
    u = Constant([10.0, 0.5, -0.5, 0.5])
    r = simulate_slack(plant, u, y0, 0.1, control_rate=100, fallback=u, free_start=True,
                       limits=ActuatorLimits(f_max=1.0, M_max=(1e-3, 2e-3, 3e-3)))
    np.testing.assert_array_equal(r.u, np.broadcast_to([1.0, 1e-3, -2e-3, 3e-3], r.u.shape))


def test_forces_act_on_both_bodies_while_slack():
    """Constant forces on a ballistic phase: the load accelerates at F_L / m_L - g e3, the drone
    at (f R e3 + F_B) / m_B - g e3, to rounding (RK4 is exact on quadratics)."""
    from hierlin.sim.conditions import Disturbance
    plant = SlackCableQuadLoad()
    f = 1.1 * P.m_B * P.g
    F_L, F_B = np.array([0.05, -0.02, 0.03]), np.array([-0.1, 0.04, 0.2])
    y0 = _free(xB=(0.1, -0.2, 1.0), vB=(0.3, 0.0, -0.2), xL=(0.0, 0.0, 0.4), vL=(0.4, -0.3, 0.8))
    u = Constant([f, 0, 0, 0])
    r = simulate_slack(plant, u, y0, 0.3, control_rate=100, fallback=u, free_start=True,
                       disturbance=Disturbance(load=tuple(F_L), drone=tuple(F_B)))
    assert r.status is hl.Status.COMPLETED and r.transitions == () and not r.taut.any()
    t = r.t[:, None]
    aB = (f * np.array([0, 0, 1.0]) + F_B) / P.m_B - np.array([0, 0, P.g])
    aL = F_L / P.m_L - np.array([0, 0, P.g])
    tol = _substep_roundoff(r)
    np.testing.assert_allclose(r.y[:, 7:10], y0[7:10] + y0[10:13] * t + 0.5 * aB * t * t, rtol=0, atol=tol)
    np.testing.assert_allclose(r.y[:, 13:16], y0[13:16] + y0[16:19] * t + 0.5 * aL * t * t, rtol=0, atol=tol)


def test_drag_slows_the_falling_slack_load_as_the_closed_form_says():
    """The load falling from rest, slack, with quadratic drag: v(t) = -v_t tanh(g t / v_t),
    z(t) = z0 - (v_t^2 / g) ln cosh(g t / v_t), v_t = sqrt(2 m_L g / (rho C_d A)); the drone at
    rest holds its weight (no airspeed, no drag)."""
    plant = SlackCableQuadLoad()
    aero = hl.Aerodynamics(load_cda=0.05)
    y0 = _free(xB=(0, 0, 0.0), xL=(0.0, 0.5, 0.8))  # the load above the drone, beside it: slack for 0.7 s
    u = Constant([P.m_B * P.g, 0, 0, 0])
    r = simulate_slack(plant, u, y0, 0.5, control_rate=100, fallback=u, free_start=True, aero=aero)
    assert r.status is hl.Status.COMPLETED and not r.taut.any()
    vt = math.sqrt(2 * P.m_L * P.g / (aero.rho * aero.load_cda))
    z = 0.8 - vt ** 2 / P.g * np.log(np.cosh(P.g * r.t / vt))
    # RK4 at 1 ms over 0.5 s; v^(5) = -vt (g / vt)^5 tanh^(5), |tanh^(5)| <= 16; z's error is at most 0.5 s times v's
    tol = rk4_bound(1e-3, 0.5, 16 * vt * (P.g / vt) ** 5)
    np.testing.assert_allclose(r.y[:, 18], -vt * np.tanh(P.g * r.t / vt), rtol=0, atol=tol)
    np.testing.assert_allclose(r.y[:, 15], z, rtol=0, atol=tol)
    assert r.y[-1, 18] > -P.g * 0.5 + 0.5  # slower than the vacuum's fall by more than 0.5 m/s
    # the drone at rest: its acceleration m_B g / m_B - g is 0 to one rounding, RK4 exact on it
    np.testing.assert_allclose(r.y[:, 7:13], np.broadcast_to(y0[7:13], (len(r.t), 6)), rtol=0,
                               atol=_substep_roundoff(r))


def test_hl_simulate_passes_aero_to_the_slack_loop():
    """(It dropped aero= silently before.)"""
    ref = hl.Hover()
    plant = SlackCableQuadLoad()
    ctrl = hl.HierarchicalController(plant, ref)
    aero = hl.Aerodynamics(wind=hl.Wind(mean=(3.0, 0.0, 0.0)))
    r = hl.fly(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100, aero=aero)
    still = hl.fly(plant, ctrl, hl.paper_initial_state(), 1.0, control_rate=100)
    assert r.settings["aero"] == repr(aero) and r.x[-1, 7] > still.x[-1, 7] + 1e-4  # blown downwind


# ---------------------------------------------------------------- bad conditions: simulate's own errors
@pytest.mark.parametrize("bad", [dict(delay=-0.01), dict(delay="1"), dict(noise="loud"), dict(limits=(1, 2)),
                                 dict(disturbance=3), dict(aero="windy"), dict(control_rate=0),
                                 dict(max_substep=-1e-3), dict(control_rate=1e6)])
def test_bad_conditions_get_simulates_errors(bad):
    ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Hover())
    kw = dict(dict(control_rate=100), **bad)
    with pytest.raises(hl.InvalidInputError) as ours:
        simulate_slack(SlackCableQuadLoad(), ctrl, hl.paper_initial_state(), 10.0, **kw)
    with pytest.raises(hl.InvalidInputError) as theirs:
        hl.fly(hl.QuadLoad(), ctrl, hl.paper_initial_state(), 10.0, **kw)
    key = next(iter(bad))
    assert key in str(ours.value)
    if key != "control_rate" or bad[key] == 0:  # (the work check names the loop it refuses)
        assert str(ours.value) == str(theirs.value)
    with pytest.raises(hl.InvalidInputError) as routed:
        hl.fly(SlackCableQuadLoad(), ctrl, hl.paper_initial_state(), 10.0, **kw)
    assert key in str(routed.value)


def test_bad_divergence_bounds_and_a_start_beyond_them_are_refused():
    ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Hover())
    x0 = hl.paper_initial_state()
    for name in ("max_error", "max_rate"):
        for v in (0, -1.0, float("nan"), "20"):
            with pytest.raises(hl.InvalidInputError, match=name):
                simulate_slack(SlackCableQuadLoad(), ctrl, x0, 1.0, control_rate=100, **{name: v})
    far = x0.copy()
    far[7:10] = (30.0, 0.0, 0.0)
    with pytest.raises(hl.InvalidInputError, match="already 30 m from the reference.*max_error = 20 m"):
        simulate_slack(SlackCableQuadLoad(), ctrl, far, 1.0, control_rate=100)
    spin = x0.copy()
    spin[6] = 150.0
    with pytest.raises(hl.InvalidInputError, match="max_rate = 100"):
        simulate_slack(SlackCableQuadLoad(), ctrl, spin, 1.0, control_rate=100)
    with pytest.raises(TypeError, match="delay"):  # an option is given once (simulate: the object; fly: fields)
        hl.simulate(SlackCableQuadLoad(), ctrl, x0, 1.0, sampling=SampleAndHold(control_rate=100), delay=0.01)


# ---------------------------------------------------------------- divergence is a status
def test_a_run_leaving_the_reference_ends_diverged_not_completed():
    """Twice the hover thrust, open loop: the vehicle climbs at g, the load passes 20 m from the
    hover reference near t = 2.02 s; the run says so instead of completing."""
    plant = SlackCableQuadLoad()
    up = Constant([2 * P.m_total * P.g, 0, 0, 0])
    r = simulate_slack(plant, up, hl.paper_initial_state(), 4.0, control_rate=100, fallback=up)
    assert r.status is hl.Status.DIVERGED and not r.success and r.status.value == "diverged"
    err = r.load_error(hl.Hover())
    assert err[-1] > 20.0 >= err[-2] and r.t_stop == r.t[-1] == pytest.approx(math.sqrt(40 / P.g), abs=0.01)
    assert "the load is" in r.message and "max_error = 20 m" in r.message
    with pytest.raises(hl.SimulationError) as info:
        simulate_slack(plant, up, hl.paper_initial_state(), 4.0, control_rate=100, fallback=up, throw=True)
    assert info.value.result.status is hl.Status.DIVERGED
    r5 = simulate_slack(plant, up, hl.paper_initial_state(), 4.0, control_rate=100, fallback=up, max_error=5.0)
    assert r5.status is hl.Status.DIVERGED and r5.t_stop == pytest.approx(math.sqrt(10 / P.g), abs=0.01)
    off = simulate_slack(plant, up, hl.paper_initial_state(), 4.0, control_rate=100, fallback=up,
                         max_error=float("inf"))
    assert off.status is hl.Status.COMPLETED and off.load_error(hl.Hover())[-1] > 70


def test_a_tumbling_drone_ends_diverged_before_the_norm_drifts():
    """A constant roll moment on a slack start (both bodies free): the drone spins up at
    M / J_xx = 50 rad/s^2 and passes 100 rad/s at 2 s."""
    plant = SlackCableQuadLoad()
    u = Constant([0.0, 0.1, 0, 0])
    y0 = _free(xB=(0, 0, 1.0), xL=(0, 0, 0.5))
    r = simulate_slack(plant, u, y0, 3.0, control_rate=100, fallback=u, free_start=True, max_error=float("inf"))
    assert r.status is hl.Status.DIVERGED and "tumbles" in r.message
    W = np.linalg.norm(r.y[:, 4:7], axis=1)
    assert W[-1] > 100 >= W[-2] and r.t_stop == pytest.approx(2.0, abs=0.011)


def test_a_law_refusing_the_load_in_free_fall_hands_the_period_to_the_fallback():
    """A refusal naming the free-fall condition N1 = 0 (the slack boundary) is the fallback's
    period, and the run goes on; a refusal of any other condition still ends it."""

    class FreeFall(Constant):
        def control_unchecked(self, t, x):
            if 0.05 <= t < 0.08:
                raise hl.SingularStateError("N1 = 0", which="input_bound", condition="N1")
            return self.u.copy()

    plant = SlackCableQuadLoad()
    ctrl = FreeFall([P.m_total * P.g, 0, 0, 0])
    fb = Constant([P.m_total * P.g, 0, 0, 1e-4])
    r = simulate_slack(plant, ctrl, hl.paper_initial_state(), 0.2, control_rate=100, fallback=fb)
    assert r.status is hl.Status.COMPLETED and r.taut.all()
    np.testing.assert_array_equal(np.flatnonzero(r.fallback), [5, 6, 7])
    assert (r.u[5:8, 3] == 1e-4).all() and (r.u[:5, 3] == 0).all() and (r.u[8:, 3] == 0).all()


def test_a_thrust_clipped_at_zero_still_hands_the_drop_to_the_fallback():
    """With f in [0, 2 hover] the law's negative thrust is clipped to 0, which under noise leaves
    a tension at rounding level (the cable swings by a hair): the law asked for a slack cable,
    so the fallback flies, as without the limits — the run recovers (it tumbled before)."""
    from hierlin.sim.conditions import ActuatorLimits, MeasurementNoise
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -2.0), t0=1.0, duration=1.2)
    plant = SlackCableQuadLoad()
    lim = ActuatorLimits(f_max=2 * P.m_total * P.g)
    r = simulate_slack(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), 8.0, control_rate=200,
                       noise=MeasurementNoise(position=1e-6, seed=0), delay=0.01, limits=lim)
    assert r.status is hl.Status.COMPLETED, r.message
    assert r.transitions == () and r.fallback.sum() == 58
    assert r.u[:, 0].min() >= 0 and r.u[:, 0].max() == 2 * P.m_total * P.g
    assert r.load_error(ref)[-1] < 0.01


def test_the_measured_noisy_drop_of_the_docs():
    """docs/slack.md: the 2 m drop with 2 mm position noise (seed 0), 10 ms delay and f <= 2 hover
    is flown by the fallback with the cable taut as without noise, then the law, taking over near
    free fall, flips the drone: the shared Watch stops the run where R(3,3) crosses zero (the
    thrust horizontal), as every held loop does — not a completed run with its error in the
    metrics (15 ms before the angular rate's check would call it DIVERGED)."""
    from hierlin.sim.conditions import ActuatorLimits, MeasurementNoise
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -2.0), t0=1.0, duration=1.2)
    plant = SlackCableQuadLoad()
    hover = P.m_total * P.g
    r = hl.fly(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), 8.0, control_rate=200,
                    noise=MeasurementNoise(position=2e-3, seed=0), delay=0.01, limits=ActuatorLimits(f_max=2 * hover))
    assert r.status is hl.Status.SINGULAR_DECOUPLING and "R(3,3)" in r.message
    assert r.transitions == () and r.fallback.sum() == 58
    assert r.t_stop == pytest.approx(1.885) and 0.7 < r.load_error(ref)[-1] < 0.9
    # a zero crossed, not the margin: with singular_margin=0 (crossings only) the same stop
    again = hl.simulate_slack(plant, hl.HierarchicalController(plant, ref), hl.paper_initial_state(), 8.0,
                              control_rate=200, noise=MeasurementNoise(position=2e-3, seed=0), delay=0.01,
                              limits=ActuatorLimits(f_max=2 * hover), singular_margin=0.0)
    assert again.status is r.status and again.t_stop == r.t_stop


def test_a_turbulence_shorter_than_the_run_is_refused_before_flying():
    import hierlin as hl
    plant = hl.SlackCableQuadLoad()
    ref = hl.Hover()
    aero = hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden("light", seed=0, duration=1.0)))
    with pytest.raises(hl.InvalidInputError, match="raise Dryden"):
        hl.simulate_slack(plant, hl.HierarchicalController(plant, ref), hl.hover_state([0.0, 0.0, 0.0]), 2.0,
                          control_rate=100, aero=aero)


def test_a_stop_of_the_watch_is_the_held_loops_sample_for_sample():
    """A taut run the shared Watch stops (the drone pitched 0.5 rad: beta1 crosses zero) is the
    held loop's run: the same samples, the last one where the condition was met included, the
    same status and message."""
    from hierlin.quadload.flatness import reference_state
    from hierlin.quadload.state import rot_to_quat
    ref = hl.Saddle(7.0)
    x0 = reference_state(ref, 0.0)
    a = 0.5
    x0[0:4] = rot_to_quat(np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]))
    law = hl.HierarchicalController(hl.QuadLoad(), ref)
    held = hl.simulate(hl.QuadLoad(), law, x0, 3.0, sampling=hl.SampleAndHold(100.0))
    slack = hl.simulate_slack(SlackCableQuadLoad(), law, x0, 3.0, control_rate=100.0)
    assert held.status is slack.status is hl.Status.SINGULAR_BETA1
    assert slack.message == held.message and slack.t_stop == held.t_final == slack.t[-1]
    np.testing.assert_array_equal(slack.t, held.t)
    np.testing.assert_array_equal(slack.x, held.x)

