"""The paper's figures (issue 16 item 9), checked by their axes and artists: no legend on a
plotting area (Figs. 2-7), Fig. 4(b) without the symmetric-log spikes, Fig. 5 showing where the
drone goes under the load (and that it does only below T* = 5.674 s, not below 6 s), Fig. 6
with rad/s and rad on separate axes."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from hierlin.quadload.flatness import flat_to_state  # noqa: E402
from hierlin.quadload.params import QuadLoadParams  # noqa: E402
from hierlin.quadload.singularity import free_fall_period  # noqa: E402
from hierlin.references.base import Saddle  # noqa: E402
from hierlin.studies import plots  # noqa: E402
from tolerances import FEW_OPS, roundoff  # noqa: E402


def _legends(fig):
    out = list(fig.legends)
    for ax in fig.axes:
        if ax.get_legend() is not None:
            out.append(ax.get_legend())
    return out


def assert_no_legend_on_axes(fig):
    """Every legend (the figure's and the axes') lies outside every plotting area."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = _legends(fig)
    assert legends, "the figure has no legend"
    for leg in legends:
        box = leg.get_window_extent(r)
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent(r)), (leg.get_texts()[0].get_text(), ax.get_title())


def _saddle_flat(T, n=401):
    ref = Saddle(period=T)
    t = np.linspace(0, T, n)
    D = ref.derivatives(t, 6)
    return D[:, 0, 0:3], flat_to_state(D[:, :, 0:3], D[:, 0:3, 3], QuadLoadParams(), t=t)


def test_fig2_and_fig7_legends_cover_no_curve():
    t = np.linspace(0, 21, 400)
    x_ref = np.column_stack([3 * np.cos(t), 3 * np.sin(t), 2 * np.cos(2 * t) + 2])
    x_L = x_ref * (1 - np.exp(-t))[:, None]
    fig = plots.fig2_load_position(t, x_L, x_ref, 7.0)
    assert len(fig.axes) == 4 and len(fig.legends) == 1
    assert [tx.get_text() for tx in fig.legends[0].get_texts()] == ["load, analytic solution", "load reference",
                                                                     "$x_L(0)$, eq. (18)"]
    assert_no_legend_on_axes(fig)
    plt.close(fig)
    h = np.column_stack([np.sin(t)] * 4)
    fig = plots.fig7_outputs(t, h, h, 1e-11 * h)
    assert_no_legend_on_axes(fig)
    plt.close(fig)
    fig = plots.fig3_monitors(t, 2 + np.sin(t), 1e11 * (2 + np.sin(t)), t, 2 + np.sin(t), 1e11 * (2 + np.sin(t)))
    assert_no_legend_on_axes(fig)
    plt.close(fig)


def test_fig4b_draws_the_magnitude_without_crossing_spikes():
    """det beta2 with zeros and poles: every drawn piece keeps one sign of det beta2, plots
    its magnitude (all values > 0 on the log axis), and no segment joins samples of opposite
    sign (what drew the +-1e14 spikes on the symmetric-log axis)."""
    s = np.linspace(0, 1, 1001)
    d_singular = 1e12 * np.sin(6 * np.pi * s + 0.3) / np.cos(4 * np.pi * s + 0.1)     # zeros and poles
    d_regular = 1e12 * (2 + np.sin(2 * np.pi * s))
    curves = [(5.0, s, np.ones_like(s), d_singular), (7.0, s, 2 * np.ones_like(s), d_regular)]
    sweep = [{"T": T, "margins": {"min_N1": T - 5.7, "max_p3": 5.7 - T, "min_R33": T - 5.9, "max_pRe3": 5.9 - T}}
             for T in np.linspace(5, 7, 9)]
    fig = plots.fig4_period_sweep(curves, sweep, 5.674, 5.947, "R33")
    ax = fig.axes[1]
    assert ax.get_yscale() == "log" and "symlog" not in ax.get_ylabel()
    n_pieces = {5.0: 0, 7.0: 0}
    for line in ax.get_lines():
        x, y = np.asarray(line.get_xdata(), dtype=float), np.asarray(line.get_ydata(), dtype=float)
        if line.get_marker() == "|" or x.size == 0:
            continue
        assert np.all(y > 0)
        for T, d in ((5.0, d_singular), (7.0, d_regular)):
            idx = np.searchsorted(s, x)
            if idx.max() < len(s) and np.allclose(s[idx], x) and np.allclose(np.abs(d[idx]), y):
                assert len(np.unique(np.sign(d[idx]))) == 1          # one sign per drawn piece
                n_pieces[T] += 1
    changes = int(np.sum(np.sign(d_singular[1:]) != np.sign(d_singular[:-1])))
    assert n_pieces[7.0] == 1 and n_pieces[5.0] == changes + 1
    ticks = [ln for ln in ax.get_lines() if ln.get_marker() == "|" and len(ln.get_xdata())]
    assert len(ticks) == 1 and len(ticks[0].get_xdata()) == changes  # each sign change marked
    assert_no_legend_on_axes(fig)
    plt.close(fig)


def test_fig5_shows_the_drone_under_the_load_only_below_T_star():
    T_star = free_fall_period(2.0, 9.81)
    periods = (5.0, 5.5, T_star, 5.7, 6.0, 7.0)
    curves, trajs = [], []
    for T in periods:
        x_L, fs = _saddle_flat(T)
        curves.append((T, np.linspace(0, 1, len(x_L)), fs.x_B[:, 2] - x_L[:, 2]))
        trajs.append((T, x_L, fs.x_B))
    sweep = []
    for T in np.linspace(5.0, 7.0, 9):
        _, fs = _saddle_flat(T)
        sweep.append({"T": T, "margins": {"max_p3": float(fs.x[:, 15].max())}})
    fig = plots.fig5_drone_below_load(curves, sweep, T_star, [trajs[0], trajs[-1]])
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    low = {T: float(np.min(lines[f"T = {T:.4g} s"].get_ydata())) for T in periods}
    # z_B - z_L = -l p3 exactly, the drone under the load (< 0) for T = 5 and 5.5 only
    np.testing.assert_allclose(lines["T = 5 s"].get_ydata(), trajs[0][2][:, 2] - trajs[0][1][:, 2])   # z_B - z_L
    # z_B - z_L from x_B = x_L - l p: a subtraction and back, a few roundings of |x_L| (<= 4 m): FEW_OPS of it
    np.testing.assert_allclose(lines["T = 5 s"].get_ydata(), -_saddle_flat(5.0)[1].x[:, 15],
                               atol=FEW_OPS * max(1.0, float(np.abs(trajs[0][1]).max())))
    assert low[5.0] < -0.4 and low[5.5] < -0.1
    assert abs(low[T_star]) < 1e-3 and low[5.7] > 0.02 and low[6.0] > 0.2        # not under it at 5.7 < T < 6
    ax = fig.axes[1]
    T_line = [ln for ln in ax.get_lines() if ln.get_label() == r"$\max p_3$ over a cycle"][0]
    np.testing.assert_allclose(T_line.get_ydata(), [r["margins"]["max_p3"] for r in sweep])
    # tol: exact: the line is drawn at the float T* passed in (matplotlib keeps it); 1e-9 tells it from the sweep's 0.25 s grid
    assert any(abs(ln.get_xdata()[0] - T_star) < 1e-9 for ln in ax.get_lines() if "T*" in ln.get_label())
    assert fig.axes[2].name == "3d"
    assert_no_legend_on_axes(fig)
    plt.close(fig)


def test_fig6_puts_rad_per_s_and_rad_on_their_own_axes():
    rng = np.random.default_rng(0)
    t = np.linspace(14, 21, 300)
    x = rng.normal(size=(300, 19))
    x[:, 0:4] /= np.linalg.norm(x[:, 0:4], axis=1, keepdims=True)
    x[:, 13:16] /= np.linalg.norm(x[:, 13:16], axis=1, keepdims=True)
    fig = plots.fig6_state_period(t, x, 7.0)
    for ax in fig.axes:
        label = ax.get_ylabel()
        assert not ("rad/s" in label and "[rad]" in label), label
        units = {ln.get_label().rsplit("[", 1)[-1] for ln in ax.get_lines() if "[" in ln.get_label()}
        assert len(units) <= 1, units
    left = [ax for ax in fig.axes if "(p, \\omega)$ [rad/s]" in ax.get_ylabel()]
    right = [ax for ax in fig.axes if ax.get_ylabel().endswith("[rad]")]
    assert len(left) == 1 and len(right) == 1 and right[0].get_shared_x_axes().joined(left[0], right[0])
    pw = np.sum(x[:, 13:16] * x[:, 16:19], axis=1)
    np.testing.assert_allclose(left[0].get_lines()[0].get_ydata(), pw)
    ang = right[0].get_lines()[0].get_ydata()
    # the same 299 trapezoids (3 operations each) summed in another order (cumsum, NumPy's pairwise sum): their
    # rounding relative to the sum of their sizes, the condition sum |terms| / |sum| of the cancelling random pw
    cond = float(np.trapezoid(np.abs(pw), t) / abs(np.trapezoid(pw, t)))
    np.testing.assert_allclose(ang[-1], np.trapezoid(pw, t), rtol=roundoff(3 * len(t), condition=cond))
    assert_no_legend_on_axes(fig)
    plt.close(fig)


@pytest.mark.parametrize("T, under", [(5.5, True), (5.7, False)])
def test_the_papers_t_less_than_6_claim_holds_only_below_t_star(T, under):
    """The number behind Fig. 5's note: max p3 over a cycle is positive at T = 5.5 s and
    -0.025 at T = 5.7 s, although both are below the paper's 6 s."""
    p3 = _saddle_flat(T, n=2001)[1].x[:, 15].max()
    assert bool(p3 > 0) is under
    if not under:
        assert p3 == pytest.approx(-0.025, abs=2e-3)
