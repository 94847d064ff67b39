"""Realistic conditions, baselines and the comparison."""
import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.control.baselines import HoverLQR, SampledDataController
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.quadload.flatness import flat_to_state
from conftest import random_states


def on_reference(ref, offset=(0.0, 0.0, 0.0)):
    D = ref.derivatives(np.array([0.0]), 6)
    x0 = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3]).x[0]
    x0[7:10] += offset
    return x0


def test_force_terms_against_newton_euler(model):
    """External forces: Newton for both bodies with the tension unknown, solved as a linear
    system, equals dynamics + force_terms."""
    from test_model import hat

    P = model.params
    rng = np.random.default_rng(8)
    e3 = np.array([0, 0, 1.0])
    for x in random_states(rng, 20):
        u = np.array([3.0, 0.01, -0.02, 0.0])
        F_L, F_B = rng.normal(size=3), rng.normal(size=3)
        p, w = x[13:16], x[16:19]
        R = np.array(hl.quat_to_rot(*x[0:4]))
        A = np.zeros((7, 7))
        b = np.zeros(7)
        A[0:3, 0:3], A[0:3, 6], b[0:3] = P.m_L * np.eye(3), p, -P.m_L * P.g * e3 + F_L
        A[3:6, 0:3], A[3:6, 3:6], A[3:6, 6] = P.m_B * np.eye(3), P.m_B * P.l * hat(p), -p
        b[3:6] = u[0] * R @ e3 + F_B - P.m_B * P.g * e3 + P.m_B * P.l * np.cross(w, np.cross(w, p))
        A[6, 3:6] = p
        sol = np.linalg.solve(A, b)
        xd = model.dynamics(x, u) + model.force_terms(x, F_L, F_B)
        np.testing.assert_allclose(xd[10:13], sol[0:3], atol=1e-12)
        np.testing.assert_allclose(xd[16:19], sol[3:6], atol=1e-12)


def test_held_law_error_grows_with_the_period(model, ctrl7):
    """The continuous law under sample-and-hold: the distance to the ideal closed loop over the
    last period is first order in the period (measured 0.386 m at 100 Hz, 0.0844 at 500 Hz)."""
    x0 = hl.paper_initial_state()
    devs = []
    for rate in (100, 500):
        res = hl.simulate(model, ctrl7, x0, t_end=21.0, control_rate=rate)
        ideal = analytic_solution(ctrl7, x0, res.t)
        sel = res.t >= 14
        devs.append(np.linalg.norm(res.x[sel, 7:10] - ideal.x[sel, 7:10], axis=1).max())
        assert res.status is hl.Status.COMPLETED
    assert 3.5 < devs[0] / devs[1] < 6.5  # ratio of periods: 5


def test_sampled_data_variant_at_100_hz(model, ctrl7):
    """Within 1 cm of the ideal closed loop over the last period at 100 Hz (measured 7.8 mm),
    second order in the period, and its tracking error no worse than the ideal law's + 1 mm."""
    x0 = hl.paper_initial_state()
    sd = SampledDataController(ctrl7, 100)
    res = hl.simulate(model, sd, x0, t_end=21.0, control_rate=100)
    ideal = analytic_solution(ctrl7, x0, res.t)
    sel = res.t >= 14
    dev = np.linalg.norm(res.x[sel, 7:10] - ideal.x[sel, 7:10], axis=1).max()
    assert dev <= 1e-2
    ideal_err = np.linalg.norm(ideal.h[sel, 0:3], axis=1).max()
    assert res.tracking_error(14.0).max() <= ideal_err + 1e-3


def test_hover_lqr_linearization_and_stability(model):
    lq = HoverLQR(model, hl.Hover(position=(0, 0, 1.0)))
    assert np.linalg.eigvals(lq.A - lq.B @ lq.K).real.max() < 0
    # hover is an equilibrium: A maps 0 to 0 and the control at hover is m g
    np.testing.assert_allclose(lq.control_unchecked(0.0, hl.hover_state([0, 0, 1.0])),
                               [model.params.m_total * model.params.g, 0, 0, 0], atol=1e-12)
    res = hl.simulate(model, lq, hl.paper_initial_state(), t_end=15.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(10.0).max() < 1e-3


def test_hover_lqr_tracks_the_saddle_with_feedforward(model):
    """Started 0.2 m off the T = 7 reference, 500 Hz: max error over the last period below
    1 cm (measured 0.94 mm); without feed-forward the plain hover LQR lags by metres (2.34 m
    measured), bounded below 3 m."""
    ref = hl.Saddle(7.0)
    x0 = on_reference(ref, (0.2, -0.1, 0.1))
    res = hl.simulate(model, HoverLQR(model, ref, feedforward=True), x0, t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 1e-2
    res = hl.simulate(model, HoverLQR(model, ref), x0, t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 3.0


def test_limits_noise_disturbance_and_mismatch(model, ctrl7):
    x0 = hl.paper_initial_state()
    lim = ActuatorLimits(f_max=4.0, M_max=0.05)
    res = hl.simulate(model, ctrl7, x0, t_end=3.0, control_rate=500, limits=lim)
    assert res.u[:, 0].max() <= 4.0 + 1e-12 and np.abs(res.u[:, 1:]).max() <= 0.05 + 1e-12
    noisy = dict(control_rate=200, noise=MeasurementNoise(position=0.01, attitude=1e-3, seed=3))
    a = hl.simulate(model, ctrl7, x0, t_end=2.0, **noisy)
    b = hl.simulate(model, ctrl7, x0, t_end=2.0, **noisy)
    np.testing.assert_array_equal(a.x, b.x)  # seeded
    c = hl.simulate(model, ctrl7, x0, t_end=2.0, control_rate=200,
                    noise=MeasurementNoise(position=0.01, attitude=1e-3, seed=4))
    assert np.abs(c.x - a.x).max() > 0
    # a constant push on the load shifts it: the law has no integral action, and the paper's
    # soft position gains (Q = I) make the offset large: measured 6.43 m for 0.01 N at hover
    hover = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0)))
    d = hl.simulate(model, hover, x0, t_end=40.0, control_rate=500,
                    disturbance=Disturbance(load=(0.01, 0.0, 0.0)))
    assert d.status is hl.Status.COMPLETED and 1.0 < d.h[-1, 1] < 20.0
    assert abs(d.h[-1, 1] - d.h[-200, 1]) < 1e-2  # settled
    # model mismatch: the plant's load is 20 % heavier than the controller believes
    heavy = hl.QuadLoad(hl.QuadLoadParams(m_L=0.12))
    m = hl.simulate(heavy, SampledDataController(ctrl7, 200), x0, t_end=21.0, control_rate=200)
    assert m.status is hl.Status.COMPLETED and m.settings["params"]["m_L"] == 0.12
    e = hl.simulate(model, ctrl7, x0, t_end=2.0, control_rate=200, delay=0.01)
    assert e.settings["delay"] == 0.01 and e.status is hl.Status.COMPLETED


def test_compare_quick(tmp_path):
    from hierlin.studies.compare import compare

    s = compare(tmp_path, quick=True)
    for name in ("compare.md", "compare.csv", "rates.csv", "rates.png", "compare.json"):
        assert (tmp_path / name).stat().st_size > 0
    rows = {(r["scenario"], r["controller"]): r for r in s["rows"]}
    assert rows[("saddle T=7 from eq. (18)", "hierarchical sampled-data")]["outcome"] == "completed"
    r100 = [r for r in s["rates"] if r["rate_hz"] == 100][0]
    assert r100["sampled_data_max_dev_from_ideal_m"] < r100["held_max_dev_from_ideal_m"] / 10


def test_geometric_controller(model):
    """Sreenath-Lee-Kumar: on the reference its input equals the flatness map's (the feed-
    forward is exact there), and it tracks the T = 7 saddle from eq. (18) at 500 Hz with a max
    error over the last period below 5 mm (measured 1.8 mm)."""
    from hierlin.control.baselines import GeometricController

    ref = hl.Saddle(7.0)
    g = GeometricController(model, ref)
    t = np.array([0.0, 1.3, 4.1])
    D = ref.derivatives(t, 6)
    fs = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3])
    for ti, xi, ui in zip(t, fs.x, fs.u):
        np.testing.assert_allclose(g(ti, xi), ui, atol=1e-10)
    res = hl.simulate(model, g, hl.paper_initial_state(), t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 5e-3


def test_robustness_study_quick():
    from hierlin.studies.compare import robustness

    r = robustness(("geometric",), quick=True, workers=2)
    row = r["table"]["geometric"]
    assert set(row) == {"rate_hz", "m_L_factor", "l_factor", "swing_rad", "offset_m", "velocity_mps"}
    assert row["rate_hz"] == 25  # the geometric law tracks even at 25 Hz on this grid
    assert len(r["runs"]) == 12
