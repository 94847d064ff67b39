"""Realistic conditions, baselines and the comparison."""
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.control.baselines import HoverLQR, SampledDataController
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.quadload.flatness import flat_to_state
from conftest import random_states
from tolerances import FEW_OPS, law_roundoff, roundoff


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
        # as test_model's Newton-Euler check: a 7x7 solve (cond 21) and ~60 operations against the
        # model's ~150 and the force terms' ~30, of the accelerations' size
        tol = roundoff(480, condition=21) * max(1.0, np.abs(sol).max())
        np.testing.assert_allclose(xd[10:13], sol[0:3], atol=tol)
        np.testing.assert_allclose(xd[16:19], sol[3:6], atol=tol)


def test_held_law_error_grows_with_the_period(model, ctrl7):
    """The continuous law under sample-and-hold: the distance to the ideal closed loop over the
    last period is first order in the period (measured 0.386 m at 100 Hz, 0.0844 at 500 Hz)."""
    x0 = hl.paper_initial_state()
    devs = []
    for rate in (100, 500):
        res = hl.fly(model, ctrl7, x0, t_end=21.0, control_rate=rate)
        ideal = analytic_solution(ctrl7, x0, res.t)
        sel = res.t >= 14
        devs.append(np.linalg.norm(res.x[sel, 7:10] - ideal.x[sel, 7:10], axis=1).max())
        assert res.status is hl.Status.COMPLETED
    assert 3.5 < devs[0] / devs[1] < 6.5  # ratio of periods: 5


def test_sampled_data_variant_at_100_hz(model, ctrl7):
    """Within 1 cm of the ideal closed loop over the last period at 100 Hz (measured 7.8 mm),
    second order in the period: halving the period (50 -> 100 Hz) divides the distance by 4
    (measured 31.6 mm -> 7.77 mm, ratio 4.06; first order would give 2), and its tracking error
    no worse than the ideal law's + 1 mm."""
    x0 = hl.paper_initial_state()
    devs = {}
    for rate in (50, 100):
        res = hl.fly(model, SampledDataController(ctrl7, rate), x0, t_end=21.0, control_rate=rate)
        assert res.status is hl.Status.COMPLETED
        ideal = analytic_solution(ctrl7, x0, res.t)
        sel = res.t >= 14
        devs[rate] = np.linalg.norm(res.x[sel, 7:10] - ideal.x[sel, 7:10], axis=1).max()
    assert devs[100] <= 1e-2
    assert 3.5 < devs[50] / devs[100] < 4.6
    ideal_err = np.linalg.norm(ideal.h[sel, 0:3], axis=1).max()
    assert res.tracking_error(14.0).max() <= ideal_err + 1e-3


def test_hover_lqr_linearization_and_stability(model):
    lq = HoverLQR(model, hl.Hover(position=(0, 0, 1.0)))
    assert np.linalg.eigvals(lq.A - lq.B @ lq.K).real.max() < 0
    # hover is an equilibrium: A maps 0 to 0 and the control at hover is m g (the coordinates of the
    # hover state on the reference are exact zeros: u_hover up to a few operations of size m g)
    mg = model.params.m_total * model.params.g
    np.testing.assert_allclose(lq.control_unchecked(0.0, hl.hover_state([0, 0, 1.0])), [mg, 0, 0, 0],
                               atol=FEW_OPS * mg)
    res = hl.fly(model, lq, hl.paper_initial_state(), t_end=15.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(10.0).max() < 1e-3


def test_hover_lqr_tracks_the_saddle_with_feedforward(model):
    """Started 0.2 m off the T = 7 reference, 500 Hz: max error over the last period below
    1 cm (measured 0.94 mm); without feed-forward the plain hover LQR lags by metres (2.34 m
    measured), bounded below 3 m."""
    ref = hl.Saddle(7.0)
    x0 = on_reference(ref, (0.2, -0.1, 0.1))
    res = hl.fly(model, HoverLQR(model, ref, feedforward=True), x0, t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 1e-2
    res = hl.fly(model, HoverLQR(model, ref), x0, t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 3.0


def test_limits_noise_and_delay(model, ctrl7):
    """Actuator limits that bind, seeded noise, and a delay whose effect is checked input by
    input (the constant force and the model mismatch have their own tests below)."""
    x0 = hl.paper_initial_state()
    # limits that bind: unlimited, the first 3 s ask for up to 4.70 N and |M1| 0.0048 N m
    lim = ActuatorLimits(f_max=4.0, M_max=0.002)
    res = hl.fly(model, ctrl7, x0, t_end=3.0, control_rate=500, limits=lim)
    assert res.u[:, 0].max() <= 4.0 and np.abs(res.u[:, 1:]).max() <= 0.002
    assert np.any(res.u[:, 0] == 4.0) and np.any(np.abs(res.u[:, 1]) == 0.002)  # both bind
    # the applied input is the law at the sampled state, clipped: the same numbers recomputed
    k = np.arange(len(res.t) - 1)  # the last sample repeats the last held input
    law = np.array([ctrl7.control_unchecked(res.t[i], res.x[i]) for i in k])
    # the flight's law (C) and control_unchecked at the same stored state: the law two ways; clipping exact
    np.testing.assert_allclose(res.u[k], np.array([lim.apply(u) for u in law]), rtol=0, atol=law_roundoff(law))
    assert np.abs(law - res.u[k]).max() > 1e-3  # and the clipping changed it
    noisy = dict(control_rate=200, noise=MeasurementNoise(position=0.01, attitude=1e-3, seed=3))
    a = hl.fly(model, ctrl7, x0, t_end=2.0, **noisy)
    b = hl.fly(model, ctrl7, x0, t_end=2.0, **noisy)
    np.testing.assert_array_equal(a.x, b.x)  # seeded
    c = hl.fly(model, ctrl7, x0, t_end=2.0, control_rate=200,
                    noise=MeasurementNoise(position=0.01, attitude=1e-3, seed=4))
    assert np.abs(c.x - a.x).max() > 0
    # delay: the input applied at t_k is the law at the state of t_k - delay (2 periods at 200 Hz)
    e = hl.fly(model, ctrl7, x0, t_end=2.0, control_rate=200, delay=0.01)
    assert e.settings["delay"] == 0.01 and e.status is hl.Status.COMPLETED
    k = np.arange(len(e.t) - 1)
    delayed = np.array([ctrl7.control_unchecked(e.t[i], e.x[max(0, i - 2)]) for i in k])
    np.testing.assert_allclose(e.u[k], delayed, rtol=0, atol=law_roundoff(delayed))  # the law two ways
    undelayed = np.array([ctrl7.control_unchecked(e.t[i], e.x[i]) for i in k])
    assert np.abs(undelayed - e.u[k]).max() > 1e-3  # a no-op delay would fail the line above


def test_constant_force_offset_equals_the_linear_closed_loop(model):
    """A constant push on the load shifts it: the law has no integral action. In the linear
    coordinates the force enters as xi' = (A + B F) xi + E d, so the steady state is
    xi = -(A + B F)^-1 E d. E is the force's effect on the controller's coordinates at hover:
    for a force d along x on the load, 1/m_L on x_L'', -g/(l m_L) on x_L^(4) (the cable swings)
    and (g/l)^2 m/(m_B m_L) on x_L^(6), where m = m_B + m_L (checked here against the
    controller's own coordinates by central differences). With the paper's soft Q = I gains:
    642.02 m per N. The simulation at 0.01 N settles at 6.42776 m against 6.42022 m predicted:
    the gap, 1.17e-3 relative, is the second-order term (4.69e-3 at 0.02 N, four times as
    much), so the linear prediction is required to hold to 2e-3 relative; a missing or a
    wrongly scaled force fails it."""
    import scipy.linalg

    P = model.params
    hover = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0)))
    xh = hl.hover_state([0.0, 0.0, 0.0])

    def xi(x):
        return np.concatenate([np.asarray(a) for a in hover.diagnostics(0.0, x).xi])

    G = model.force_terms(xh, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    E_fd = (xi(xh + 1e-6 * G) - xi(xh - 1e-6 * G)) / 2e-6
    w2 = P.g / P.l
    E = np.zeros(16)
    E[[3, 5, 7]] = np.array([1.0, -w2, w2**2 * (P.m_B + P.m_L) / P.m_B]) / P.m_L  # the x_L block: 2..7
    np.testing.assert_allclose(E_fd, E, rtol=1e-6, atol=1e-6 * np.abs(E).max())
    steady = -np.linalg.solve(scipy.linalg.block_diag(*hover.closed_loop), E)
    assert steady[2] == pytest.approx(642.02, abs=0.01)
    force = 0.01
    # sample-and-hold at 100 Hz with one RK4 step per period: at rest the held input is the
    # continuous one, so the equilibrium is the continuous law's
    d = hl.fly(model, hover, hl.paper_initial_state(), t_end=40.0, control_rate=100,
                    max_substep=0.01, disturbance=Disturbance(load=(force, 0.0, 0.0)))
    assert d.status is hl.Status.COMPLETED
    assert abs(d.h[-1, 1] - d.h[-100, 1]) < 1e-5  # settled: moved < 10 um in the last second
    assert d.h[-1, 1] == pytest.approx(steady[2] * force, rel=2e-3)
    # no y offset: from hover at the origin with a force along x every y entry (x_L2, v_L2, p2, omega1, q1,
    # Omega_B1) is a sum of products with a factor that is an exact zero, in any order or rounding: 0 exactly;
    # z of second order (6.8e-4)
    assert d.h[-1, 2] == 0.0 and abs(d.h[-1, 0]) < 2e-3


def test_heavier_load_than_modelled_sags_by_the_predicted_amount(model):
    """Model mismatch: the plant's load is 20 % heavier than the controller believes. At rest
    the extra weight dm g acts as a vertical force on the load; layer 1 (z_L, relative degree 2,
    gain F1 = [-1, -sqrt 3]) sets f = m (g + v) with v = F1[0] z, so the load hangs at
    z = dm g / (m F1[0]) = -0.654 m. A plant that ignored the mismatch would hover at 0."""
    hover = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0)))
    P = model.params
    heavy = hl.QuadLoad(hl.QuadLoadParams(m_L=1.2 * P.m_L))
    res = hl.simulate(heavy, hover, hl.paper_initial_state(), t_end=30.0)
    assert res.status is hl.Status.COMPLETED and res.settings["params"]["m_L"] == pytest.approx(0.12)
    predicted = 0.2 * P.m_L * P.g / ((P.m_B + P.m_L) * hover.gains[0][0])
    assert predicted == pytest.approx(-0.654)
    assert res.h[-1, 0] == pytest.approx(predicted, abs=1e-6)
    # a vertical flight from hover at the origin: x, y and the yaw (q3) are sums of products with an exact
    # zero factor, in any order or rounding: 0 exactly
    np.testing.assert_array_equal(res.h[-1, 1:], 0.0)


@pytest.mark.xdist_group("compare")
def test_compare_quick(compare_quick):
    """compare --quick (the suite's one run, conftest.compare_quick): the tables, and per scenario
    a trajectory figure (issue 16 item 4) drawn from the runs of the table (each controller's
    line ends where its run ended), written as a PNG that loads and is not blank, listed in
    compare.md and compare.json."""
    import json

    import matplotlib.image as mpimg

    from hierlin.studies import compare as cmp
    from test_plots import _legend_clear_of_axes

    tmp_path, _, figures = compare_quick
    s = json.loads((tmp_path / "compare.json").read_text())
    scenarios = cmp.SCENARIOS(quick=True)
    pngs = [scen.figure for scen in scenarios]
    assert pngs == ["trajectories_saddle_T7.png", "trajectories_step_2m.png", "trajectories_saddle_T6.2_offset.png"]
    assert s["files"] == list(cmp.FILES) + pngs
    assert json.loads((tmp_path / "compare.json").read_text())["files"] == s["files"]
    for name in s["files"]:
        assert (tmp_path / name).stat().st_size > 0
    md = (tmp_path / "compare.md").read_text()
    for scen in scenarios:
        assert f"- {scen.name}: [`{scen.figure}`]({scen.figure})" in md
        im = mpimg.imread(tmp_path / scen.figure)
        assert im.shape[0] > 400 and im.shape[1] > 1000, scen.figure
        gray = im[..., :3].mean(axis=2)
        assert gray.std() > 0.05 and (gray < 0.5).mean() > 0.005, scen.figure  # curves and text, not blank
    rows = {(r["scenario"], r["controller"]): r for r in s["rows"]}
    assert rows[("saddle T=7 from eq. (18)", "hierarchical sampled-data")]["outcome"] == "completed"
    r100 = [r for r in s["rates"] if r["rate_hz"] == 100][0]
    assert r100["sampled_data_max_dev_from_ideal_m"] < r100["held_max_dev_from_ideal_m"] / 10

    # the saddle from eq. (18) by its artists: both hover LQRs stop early there (slack cable)
    scen = scenarios[0]
    fig = figures[scen.figure]
    assert len(fig.axes) == 3 and all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig)                                   # closed once saved: a canvas to measure on
    _legend_clear_of_axes(fig)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    stopped = {c for (sc, c), r in rows.items() if sc == scen.name and r["outcome"] != "completed"}
    assert stopped == {"hover LQR", "hover LQR + flatness feed-forward"}
    t_ref = np.linspace(0.0, scen.t_end, 50)
    ref = scen.reference.derivatives(t_ref, 0)[:, 0, 0:3]
    for k, ax in enumerate(fig.axes):
        lines = [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]
        for c in cmp.LABELS.values():
            r = rows[(scen.name, c)]
            mine = [ln for ln in lines if ln.get_label().split(": stopped")[0] == c]
            assert len(mine) == 1, (k, c)                      # one line per controller in each axes
            x, y = mine[0].get_data()
            if k > 0:                                          # against time: up to where the run ended
                assert x[0] == 0.0 and x[-1] == pytest.approx(r["t_final"])
            if c in stopped:
                assert mine[0].get_label() == f"{c}: stopped at t = {r['t_final']:.3g} s (slack cable)"
                assert mine[0].get_label() in legend
                marks = [ln for ln in ax.get_lines() if ln.get_marker() == "X"
                         and ln.get_color() == mine[0].get_color()]
                assert len(marks) == 1 and marks[0].get_xdata()[0] == x[-1] and marks[0].get_ydata()[0] == y[-1]
        assert sum(ln.get_marker() == "X" for ln in ax.get_lines()) == len(stopped)
        if k < 2:                                              # the reference: top view and altitude
            rx, ry = [ln for ln in lines if ln.get_label() == "reference"][0].get_data()
            if k == 0:
                assert np.hypot(rx, ry).max() == pytest.approx(3.0, rel=1e-6)   # the saddle's circle, r = 3 m
            else:
                np.testing.assert_allclose(np.interp(t_ref, rx, ry), ref[:, 2], atol=1e-3)
    assert fig.axes[2].get_yscale() == "log" and "where a run stopped" in legend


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
        # the same input by two formulas of the law's size (LAW_OPERATIONS each): roundoff(8000,
        # condition=LAW_CONDITION) = 2e-11, within LAW_ROUNDOFF (law_roundoff)
        np.testing.assert_allclose(g(ti, xi), ui, atol=law_roundoff(ui))
    res = hl.fly(model, g, hl.paper_initial_state(), t_end=21.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.tracking_error(14.0).max() < 5e-3


def test_robustness_study_quick():
    from hierlin.studies.compare import robustness

    r = robustness(("geometric",), quick=True, workers=2)
    row = r["table"]["geometric"]
    assert set(row) == {"rate_hz", "m_L_factor", "l_factor", "swing_rad", "offset_m", "velocity_mps"}
    assert row["rate_hz"] == 25  # the geometric law tracks even at 25 Hz on this grid
    assert len(r["runs"]) == 12
