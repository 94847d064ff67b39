import math

import numpy as np
import pytest

import hierlin as hl
from hierlin.studies.certify import certify, trajectory_metrics
from hierlin.quadload.flatness import flat_to_state
from hierlin.quadload.singularity import critical_period
from hierlin.references.trajectories import Circle, FigureEight, Step, Waypoints, load_waypoints, min_derivative_spline
from tolerances import roundoff, run_ode_bound

WP = [[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]]
REFS = [Circle(period=6.0, radius=1.5, center=(1, 2), height=3), FigureEight(period=9.0, climb=0.5),
        Step(start=(0, 0, 0), end=(1, 2, 0.5), t0=0.5, duration=2.0),
        Waypoints(WP, total_time=8.0, allocation="distance"), Waypoints(WP, total_time=8.0), hl.Saddle(6.5)]
#: the rounding of Horner's rule, relative to the test's e_k: measured up to 50 for the
#: distance-timed path, 111 (order 3) for the optimized times, whose short middle segment
#: (1.18 s of 8) has larger coefficients; 100 e_k and 200 e_k are asserted
FD_FACTOR = {"optimal": 200.0}


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__ + ("-" + r.allocation if isinstance(r, Waypoints) else ""))
def test_derivatives_against_finite_differences(ref):
    """Central differences of derivative k-1 agree with derivative k, k = 1..7, within what
    the difference's own error allows. With h = 1e-5 s that error is about
    e_k = h^2 / 6 max|x^(k+2)| (truncation) + 2.3e-16 max|x^(k-1)| / h (one-ulp rounding of
    the two evaluations, amplified by 1/h); measured, the error is 1 to 3.3 e_k for the
    sinusoids (the rounding of the argument w t adds a few ulps) and up to 50 e_k for the
    degree-13 polynomials (Horner's rule on coefficients ~1e4 times their sum loses tens of
    ulps). The tolerance is 100 e_k, 4e-9 to 1e-7 of each derivative's largest value, where the earlier
    1e-6 (1 + max|x^(k)|) max(1, max|x^(k-1)|) was 270 to 800,000 times the errors."""
    t = np.linspace(0.05, 7.9, 23)
    h = 1e-5
    D = ref.derivatives(t, 9)
    Dp, Dm = ref.derivatives(t + h, 7), ref.derivatives(t - h, 7)
    factor = FD_FACTOR.get(getattr(ref, "allocation", None), 100.0)
    for k in range(1, 8):
        fd = (Dp[:, k - 1] - Dm[:, k - 1]) / (2 * h)
        e_k = h**2 / 6 * np.abs(D[:, k + 2]).max() + 2.3e-16 * np.abs(D[:, k - 1]).max() / h
        assert np.abs(fd - D[:, k]).max() <= factor * e_k, (k, ref)
        # so that the test can fail: an error of 1e-6 of the largest value of a derivative is
        # beyond the tolerance at every order (measured: the tolerance is 4e-9 to 1e-7 of it)
        assert factor * e_k < 1e-6 * np.abs(D[:, k]).max(), (k, ref)


def test_closed_forms():
    c = Circle(period=5.0, radius=2.0, center=(1.0, -1.0), height=2.0)
    t = np.linspace(0, 5, 11)
    D = c.derivatives(t, 2)
    np.testing.assert_allclose((D[:, 0, 0] - 1) ** 2 + (D[:, 0, 1] + 1) ** 2, 4.0)
    w = 2 * np.pi / 5
    np.testing.assert_allclose(np.hypot(D[:, 2, 0], D[:, 2, 1]), 2 * w**2)  # centripetal
    f = FigureEight(period=4.0, size=2.0)
    D = f.derivatives(t, 1)
    # tol: (a/2) sin(2 w t) vs sin(pi t), arguments <= 5 pi formed two ways: roundoff(10, scale=16) = 1e-13 (kept)
    np.testing.assert_allclose(D[:, 0, 1], np.sin(np.pi * t), atol=1e-12)
    x, y = D[:, 0, 0], D[:, 0, 1]
    # tol: Gerono, ~20 ops on values <= 4 from arguments <= 5 pi: roundoff(20, scale=16) = 1.6e-13 (1e-12 kept)
    np.testing.assert_allclose(y**2, x**2 * (1 - (x / 2) ** 2), atol=1e-12)


def test_single_segment_is_the_order_6_smoothstep():
    """S_6(x) = x^7 sum_n C(6+n, n) C(13, 6-n) (-x)^n: the unique degree-13 polynomial with
    S(0) = 0, S(1) = 1 and derivatives 1..6 zero at both ends."""
    c = min_derivative_spline([0.0, 1.0], [0.0, 1.0], r=7)[0]
    ref = np.zeros(14)
    for n in range(7):
        ref[7 + n] = math.comb(6 + n, n) * math.comb(13, 6 - n) * (-1) ** n
    # tol: the solve is refined to REFINE_TOL = 1e-13 of the largest coefficient; 1e-7 kept, looser
    np.testing.assert_allclose(c, ref, atol=1e-7 * np.abs(ref).max())


def test_waypoints_pass_through_and_are_C6():
    w = Waypoints(WP, total_time=10.0)
    D = w.derivatives(np.array(w.times), 6)
    # tol: refined solve: a knot row's residual <= eps sum|c_j|, Horner the same: 2·14·676·eps = 4e-12 (kept)
    np.testing.assert_allclose(D[:, 0, :3], WP, atol=1e-10)
    for tk in w.times:
        a, b = w.derivatives(np.array([tk - 1e-9, tk + 1e-9]), 6)
        assert np.abs(a - b).max() < 1e-5 * (1 + np.abs(a).max())
    # tol: rest rows' residual + Horner at the end: 2 eps sum_j perm(j, k)|c_j| / h^k <= 1.8e-13 (k = 6); kept
    np.testing.assert_allclose(w.derivatives(np.array([0.0, 10.0, 12.0]), 6)[:, 1:], 0, atol=1e-9)
    assert w.smoothness() == 6


def test_min_derivative_spline_minimizes():
    """Adding any admissible perturbation (a C^(2r-2) piecewise polynomial with the same knots
    vanishing at the knots with rest-to-rest ends) does not lower the r-th derivative energy."""
    times, vals, r = np.array([0.0, 1.0, 2.5, 3.0]), np.array([0.0, 1.0, -1.0, 0.5]), 4
    c = min_derivative_spline(times, vals, r)

    def energy(coeffs):
        total = 0.0
        tau = np.linspace(0, 1, 2001)
        for i, ci in enumerate(coeffs):
            h = times[i + 1] - times[i]
            d = np.polynomial.polynomial.polyder(ci, r)
            total += np.trapezoid(np.polynomial.polynomial.polyval(tau, d) ** 2, tau) / h ** (2 * r - 1)
        return total

    E = energy(c)
    # tol: two trapezoid energies (3 × 2001 samples, ~6e4 ops) of size E = 4e5: roundoff(6e4, scale=E) = 2e-7
    tol = roundoff(6e4, scale=E)
    for extra in (1, 2):  # rest to rest to higher order: admissible, so not better
        assert energy(min_derivative_spline(times, vals, r + extra)) >= E - tol
    rng = np.random.default_rng(0)
    # eps tau^r (1 - tau)^r on one segment: vanishes to order r - 1 at both of its ends
    b = np.polynomial.polynomial.polymul(np.polynomial.polynomial.polypow([0, 1], r),
                                         np.polynomial.polynomial.polypow([1, -1], r))
    for seg in range(3):
        for eps in rng.normal(size=3):
            pert = [np.polynomial.polynomial.polyadd(ci, eps * b if i == seg else 0 * b) for i, ci in enumerate(c)]
            assert energy(pert) >= E - tol


def test_load_waypoints(tmp_path):
    (tmp_path / "w.csv").write_text("x,y,z,t\n0,0,0,0\n1,0,0,2\n1,1,0.5,5\n")
    w = load_waypoints(tmp_path / "w.csv")
    assert w.times == (0.0, 2.0, 5.0)
    (tmp_path / "w.toml").write_text("points = [[0, 0, 0], [1, 0, 0], [1, 1, 0.5]]\ntotal_time = 6.0\n")
    w2 = load_waypoints(tmp_path / "w.toml")
    assert w2.total_time == 6.0 and len(w2.points) == 3
    (tmp_path / "bad.csv").write_text("x,y\n0,0\n1,1\n")
    with pytest.raises(hl.InvalidInputError, match="header"):
        load_waypoints(tmp_path / "bad.csv")


def test_certificate_reproduces_the_papers_sweep():
    for T, ok in ((5.0, False), (6.0, True), (6.5, True), (7.0, True)):
        assert certify(hl.Saddle(T), search=False).regular is ok
    cert = certify(hl.Saddle(7.0))
    T_c, cond = critical_period(lo=5.0, hi=7.0)
    assert cert.fastest["value"] == pytest.approx(T_c, abs=2e-3) and cert.fastest["condition"] == cond


def _metrics_from_run(model, ctrl, res):
    a_Lz = model.dynamics(res.x, res.u)[:, 12]
    return trajectory_metrics(res.t, res.x, res.u, res.tension, a_Lz + model.params.g)


def test_certificate_agrees_with_simulation(model):
    """Margins along the analytic transient equal those recorded by the simulation (1e-6)."""
    x0 = hl.paper_initial_state()
    cert = certify(hl.Saddle(7.0), x0=x0, t_end=21.0, n_samples=2101, search=False)
    ctrl = hl.HierarchicalController(model, hl.Saddle(7.0))
    res = hl.simulate(model, ctrl, x0, t_end=21.0, t_eval=np.linspace(0, 21, 2101))
    m = _metrics_from_run(model, ctrl, res)
    for key in ("min_N1", "max_p3", "min_R33", "max_pRe3", "min_tension", "max_thrust",
                "max_tilt_deg", "max_swing_deg"):
        assert m[key] == pytest.approx(cert.transient[key], abs=1e-6), key
    np.testing.assert_allclose(m["max_abs_moment"], cert.transient["max_abs_moment"], atol=1e-6)


def test_waypoint_flight_is_flown_as_certified(model):
    w = Waypoints(WP, total_time=8.0)
    D = w.derivatives(np.array([0.0]), 6)
    x0 = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3]).x[0]
    x0[7:10] += [0.2, -0.1, 0.1]
    cert = certify(w, x0=x0, t_end=13.0, n_samples=1301)
    assert cert.regular and cert.fastest["kind"] == "total_time"
    ctrl = hl.HierarchicalController(model, w)
    res = hl.simulate(model, ctrl, x0, t_end=13.0, t_eval=np.linspace(0, 13, 1301))
    # the linear response is exact, so h - L is the integration's error: the run's own bound
    assert res.status is hl.Status.COMPLETED and np.all(res.max_deviation <= run_ode_bound(res))
    m = _metrics_from_run(model, ctrl, res)
    for key in ("min_N1", "max_p3", "min_R33", "max_pRe3", "min_tension"):
        assert m[key] == pytest.approx(cert.transient[key], abs=1e-6), key
    # faster than the fastest regular total time: certified singular, and the flight stops
    # where and how the certificate says: its condition (p, R e3) = 0 makes beta1 vanish, so
    # SINGULAR_BETA1, at the certified time to within the certificate's sample spacing
    fast = w.with_total_time(0.9 * cert.fastest["value"])
    cf = certify(fast, search=False)
    assert not cf.regular and cert.fastest["condition"] == "pRe3"
    where, t_cert, condition = cf.first_failure
    assert (where, condition) == ("reference", "pRe3")
    D = fast.derivatives(np.array([0.0]), 6)
    x0f = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3]).x[0]
    resf = hl.simulate(model, hl.HierarchicalController(model, fast), x0f, t_end=fast.total_time + 2)
    assert resf.status is hl.Status.SINGULAR_BETA1
    assert "(p, R e3) = 0" in resf.message
    spacing = cf.settings["t_end_reference"] / (cf.settings["n_samples"] - 1)
    assert abs(resf.t_final - t_cert) <= spacing, (resf.t_final, t_cert, spacing)


def test_cli_certify(tmp_path, capsys):
    from hierlin.cli import main

    assert main(["certify", "saddle", "--period", "7", "--x0", "paper", "--json", str(tmp_path / "c.json")]) == 0
    assert "REGULAR" in capsys.readouterr().out
    assert main(["certify", "saddle", "--period", "5", "--no-search"]) == 1


# --------------------------------------------------------------------------------------------
# Issue 16 item 5: knot times by optimization, the excursion bounded and reported
# --------------------------------------------------------------------------------------------

def test_issue16_waypoints_stay_near_their_waypoints():
    """Distance-proportional times took the path to y = 3.32 m, z = 2.33 m with x running
    backwards (every waypoint has |y| <= 1, 0 <= z <= 1, x increasing); the optimized times keep
    it within 0.2 m of the waypoints' range and x monotone, C^6 as before."""
    w = Waypoints(WP, total_time=8.0)
    assert w.allocation == "optimal" and w.total_time == 8.0 and w.times[-1] == 8.0
    t = np.linspace(0, 8, 8001)
    D = w.derivatives(t, 1)
    x, y, z = D[:, 0, 0], D[:, 0, 1], D[:, 0, 2]
    assert -1.2 <= y.min() and y.max() <= 1.2 and -0.2 <= z.min() and z.max() <= 1.2
    # tol: x monotone, as the waypoints' x; x' = 0 at the rest ends, Horner there 2 eps sum j|c_j| / h = 2.2e-12
    assert np.all(D[:, 1, 0] >= -1e-9)
    # tol: as in test_waypoints_pass_through_and_are_C6: 4e-12 (kept)
    np.testing.assert_allclose(w.derivatives(np.array(w.times), 0)[:, 0, :3], WP, atol=1e-10)
    assert w.smoothness() == 6 and w.max_order is None
    for tk in w.times:                                     # C^6 at the optimized knots too
        a, b = w.derivatives(np.array([tk - 1e-9, tk + 1e-9]), 6)
        assert np.abs(a - b).max() < 1e-5 * (1 + np.abs(a).max())
    # the reported excursion is what the samples show
    e = w.excursion()
    assert e["allocation"] == "optimal" and e["max_overshoot_m"] < 0.05
    assert e["max_overshoot_m"] == pytest.approx(max(y.max() - 1.0, z.max() - 1.0, 0.0), abs=1e-3)
    old = Waypoints(WP, total_time=8.0, allocation="distance")
    assert old.excursion()["max_overshoot_m"] > 2.0 and old(t)[:, 1].max() > 3.0   # the issue's loop


def test_optimal_times_minimize_the_spline_cost():
    """The optimized durations beat every nearby allocation with the same total time, and the
    distance-proportional one, on the cost the spline minimizes."""
    from hierlin.references.trajectories import spline_cost
    w = Waypoints(WP, total_time=8.0)
    J = spline_cost(w._stack, w._knots, 7)
    d = Waypoints(WP, total_time=8.0, allocation="distance")
    assert J < spline_cost(d._stack, d._knots, 7)
    rng = np.random.default_rng(3)
    h = np.diff(w.times)
    for _ in range(6):
        hp = h * np.exp(0.05 * rng.normal(size=h.size))
        hp *= 8.0 / hp.sum()
        v = Waypoints(WP, times=np.concatenate([[0], np.cumsum(hp)]).clip(max=8.0))
        assert J <= spline_cost(v._stack, v._knots, 7) * (1 + 1e-6)


def test_spline_cost_against_quadrature():
    from hierlin.references.trajectories import spline_cost
    w = Waypoints(WP, total_time=8.0)
    t = np.linspace(0, 8, 200001)
    d7 = w.derivatives(t, 7)[:, 7, :3]
    assert spline_cost(w._stack, w._knots, 7) == pytest.approx(np.trapezoid(np.sum(d7 ** 2, axis=1), t), rel=1e-4)


def test_max_excursion_reallocates_or_refuses():
    w = Waypoints(WP, total_time=8.0, max_excursion=0.01)
    assert w.excursion()["max_overshoot_m"] <= 0.01 and w.total_time == 8.0
    t = np.linspace(0, 8, 8001)
    y = w(t)[:, 1]
    # the bound holds on the excursion's 129 samples a segment; between them y rises by at most
    # max|y''| (dt / 2)^2 / 2, dt the longest segment over 128
    between = 0.5 * np.abs(w.derivatives(t, 2)[:, 2, 1]).max() * (np.diff(w.times).max() / 256) ** 2
    assert y.max() <= 1.0 + 0.01 + between
    with pytest.raises(hl.InvalidInputError, match=r"overshoots the box of waypoints 1 and 2 by 2\.7\d* m, beyond "
                                                   r"max_excursion = 0\.5 m \(knot times: distance\); add a waypoint"):
        Waypoints(WP, total_time=8.0, allocation="distance", max_excursion=0.5)
    with pytest.raises(hl.InvalidInputError, match=r"allocation must be one of \['optimal', 'distance'\]"):
        Waypoints(WP, total_time=8.0, allocation="fast")
    with pytest.raises(hl.InvalidInputError, match=r"allocation = 'optimal' chooses the knot times, but times are given"):
        Waypoints(WP, times=[0, 1, 2, 3], allocation="optimal")
    with pytest.raises(hl.InvalidInputError, match=r"max_excursion must be a positive finite number"):
        Waypoints(WP, total_time=8.0, max_excursion=-1)
    # rescaling keeps the shape, hence the excursion
    assert w.with_total_time(16.0).excursion()["max_overshoot_m"] == pytest.approx(w.excursion()["max_overshoot_m"])


def test_certificate_reports_the_excursion(tmp_path):
    import json

    from conftest import run_cli
    w = Waypoints(WP, total_time=8.0)
    cert = certify(w, search=False)
    e = cert.excursion
    assert e["max_polyline_distance_m"] == pytest.approx(w.excursion()["max_polyline_distance_m"])
    assert "max distance from the waypoint polyline" in cert.describe()
    assert cert.as_dict()["excursion"]["max_overshoot_m"] == pytest.approx(e["max_overshoot_m"])
    assert certify(hl.Saddle(7.0), search=False).excursion is None
    (tmp_path / "w.toml").write_text("points = [[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]]\ntotal_time = 8.0\n")
    out = run_cli("certify", tmp_path / "w.toml", "--no-search", "--json", tmp_path / "c.json")
    assert out.returncode == 0, out.stderr
    assert f"max distance from the waypoint polyline {e['max_polyline_distance_m']:.3g} m" in out.stdout
    doc = json.loads((tmp_path / "c.json").read_text())
    # tol: the same computation (the knot-time optimizer's included) again: equal bits; 1e-9 kept
    assert doc["excursion"]["max_overshoot_m"] == pytest.approx(e["max_overshoot_m"], abs=1e-9)


def test_waypoint_files_and_scenarios_take_allocation_and_max_excursion(tmp_path):
    from hierlin.studies.scenario import load_scenario
    pts = "points = [[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]]\ntotal_time = 8.0\n"
    (tmp_path / "d.toml").write_text(pts + 'allocation = "distance"\n')
    assert load_waypoints(tmp_path / "d.toml").allocation == "distance"
    (tmp_path / "m.toml").write_text(pts + 'allocation = "distance"\nmax_excursion = 0.5\n')
    with pytest.raises(hl.InvalidInputError, match=r"m\.toml: the path overshoots the box of waypoints 1 and 2"):
        load_waypoints(tmp_path / "m.toml")
    (tmp_path / "b.toml").write_text(pts + 'allocation = "quick"\n')
    with pytest.raises(hl.InvalidInputError, match=r"b\.toml: allocation must be one of \['optimal', 'distance'\]"):
        load_waypoints(tmp_path / "b.toml")
    (tmp_path / "s.toml").write_text('[reference]\nkind = "waypoints"\n' + pts + "max_excursion = 0.05\n"
                                     "[run]\nt_end = 9.0\n")
    _, ctrl, _, _ = load_scenario(tmp_path / "s.toml").build()
    assert ctrl.reference.max_excursion == 0.05 and ctrl.reference.excursion()["max_overshoot_m"] <= 0.05
