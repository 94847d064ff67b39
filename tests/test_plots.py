"""hierlin.plots, ``hierlin plot DIR`` and ``hierlin simulate ... --plot`` (issue 16 item 4), and
the animation's legend (item 9): the command line in process (``conftest.run_cli``), the PNGs loaded back,
the figures checked by their axes and artists."""
import csv
import inspect
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from PIL import Image  # noqa: E402

import hierlin as hl  # noqa: E402
import hierlin.plots as hp  # noqa: E402
from hierlin.sim.conditions import ActuatorLimits  # noqa: E402
from conftest import run_cli  # noqa: E402
from tolerances import FEW_OPS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WAYPOINTS = [[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]]


def _hierlin(*args):
    return run_cli(*args)


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_plots")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """examples/waypoints_100hz.toml run with --plot (it writes result.csv too)."""
    d = tmp_path_factory.mktemp("plots") / "run"
    out = _hierlin("simulate", ROOT / "examples" / "waypoints_100hz.toml", "--out", d, "--plot")
    assert out.returncode == 0, out.stderr
    return d, out.stdout


def test_simulate_plot_writes_and_names_every_png(run_dir):
    d, stdout = run_dir
    for name in hp.PLOT_FILES:
        assert f"  {d / name}\n" in stdout  # under the closing "wrote:" list
        im = np.asarray(Image.open(d / name).convert("L"), dtype=float)
        assert im.shape[0] > 300 and im.shape[1] > 600 and im.std() > 10, name   # drawn, not blank


def test_plot_command_rewrites_only_with_force(run_dir, tmp_path):
    d, _ = run_dir
    again = _hierlin("plot", d)
    assert again.returncode == 2 and "exists; pass --force" in again.stderr
    again = _hierlin("plot", d, "--force")
    assert again.returncode == 0 and all(f"  {d / name}\n" in again.stdout for name in hp.PLOT_FILES)
    missing = _hierlin("plot", tmp_path)
    assert missing.returncode == 2 and "holds no result.npz or result.csv" in missing.stderr


def test_load_run_reads_the_reference_and_its_waypoints(run_dir):
    d, _ = run_dir
    run = hp.load_run(d)
    with np.load(d / "result.npz") as z:
        np.testing.assert_array_equal(run.x, z["x"])
        np.testing.assert_array_equal(run.u, z["u"])
    np.testing.assert_array_equal(run.waypoints, WAYPOINTS)
    ref = hl.Waypoints(WAYPOINTS, total_time=8.0)
    np.testing.assert_array_equal(run.waypoint_times, ref.times)
    # the scenario's reference rebuilt from result.json: the same constructor on the same points and
    # total_time, evaluated by the same call at the same times: equal bits
    np.testing.assert_array_equal(run.reference, ref(run.t))
    assert run.params.m_L == pytest.approx(0.11) and "waypoints_100hz.toml: completed" in run.title


def _old_csv(src: Path, dst: Path):
    """result.csv as earlier versions wrote it (t, x0..x18, f, M1..M3, h1..h4, tension) from
    today's named columns (docs/results.md)."""
    with open(src) as fh:
        rows = list(csv.reader(fh))
    header, data = rows[0], np.array(rows[1:], dtype=float)
    col = {h: i for i, h in enumerate(header)}
    state = ["q0", "q1", "q2", "q3", "Omega_B1", "Omega_B2", "Omega_B3", "x_L1", "x_L2", "x_L3", "v_L1", "v_L2",
             "v_L3", "p1", "p2", "p3", "omega1", "omega2", "omega3"]
    old = (["t"] + [f"x{i}" for i in range(19)] + ["f", "M1", "M2", "M3", "h1", "h2", "h3", "h4", "tension"])
    new = ["t"] + state + ["f", "M1", "M2", "M3", "e_z", "e_x", "e_y", "e_psi", "tension"]
    with open(dst, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(old)
        for k in range(len(data)):
            w.writerow([repr(float(data[k, col[n]])) for n in new])


def test_load_run_reads_old_and_named_csv_columns(run_dir, tmp_path):
    d, _ = run_dir
    want = hp.load_run(d)
    for kind in ("old", "named"):
        e = tmp_path / kind
        e.mkdir()
        shutil.copy(d / "result.json", e / "result.json")
        if kind == "named":
            shutil.copy(d / "result.csv", e / "result.csv")          # today's columns (docs/results.md)
        else:
            _old_csv(d / "result.csv", e / "result.csv")             # t, x0..x18, f, M1..M3, h1..h4, tension
        got = hp.load_run(e)                                           # no result.npz: the CSV is read
        # the CSV holds each double's shortest round-trip text (_old_csv writes repr of the parsed floats)
        # and float() parses it correctly rounded: the same doubles; the reference rebuilt from the same
        # result.json and evaluated at those times by the same call: equal bits
        np.testing.assert_array_equal(got.x, want.x)
        np.testing.assert_array_equal(got.u, want.u)
        np.testing.assert_array_equal(got.tension, want.tension)
        np.testing.assert_array_equal(got.reference[:, :3], want.reference[:, :3])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "result.csv").write_text("t,x_L,y_L\n0,0,0\n")
    with pytest.raises(hl.HierlinError, match=r"no column for x\[0\]"):
        hp.load_run(bad)


def _legend_clear_of_axes(fig):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    for leg in fig.legends:
        box = leg.get_window_extent(r)
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent(r)), "the legend lies on an axes"


def test_tracking_3d_by_artists(run_dir):
    run = hp.load_run(run_dir[0])
    fig = hp.plot_tracking_3d(run)
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    xs, ys, zs = lines["load $x_L$"].get_data_3d()
    np.testing.assert_array_equal(np.column_stack([xs, ys, zs]), run.x_L)
    np.testing.assert_allclose(np.column_stack(lines["load reference"].get_data_3d()), run.reference[:, :3])
    np.testing.assert_allclose(np.column_stack(lines["drone $x_B = x_L - l p$"].get_data_3d()),
                               run.x_L - run.l * run.x[:, 13:16])
    wp = [c for c in ax.collections if c.get_label() == "waypoints"]
    assert len(wp) == 1
    np.testing.assert_allclose(np.column_stack(wp[0]._offsets3d), WAYPOINTS)
    _legend_clear_of_axes(fig)
    plt.close(fig)


def test_per_axis_errors_inputs_monitors_by_artists(run_dir):
    run = hp.load_run(run_dir[0])
    fig = hp.plot_tracking(run)
    assert len(fig.axes) == 3
    for k, ax in enumerate(fig.axes):
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        np.testing.assert_array_equal(lines["load $x_L$"].get_ydata(), run.x_L[:, k])
        np.testing.assert_array_equal(lines["waypoints"].get_xdata(), run.waypoint_times)
        np.testing.assert_array_equal(lines["waypoints"].get_ydata(), np.array(WAYPOINTS)[:, k])
    _legend_clear_of_axes(fig)
    plt.close(fig)

    fig = hp.plot_errors(run)
    norm = fig.axes[1].get_lines()[0].get_ydata()
    np.testing.assert_allclose(norm, np.linalg.norm(run.x_L - run.reference[:, :3], axis=1))
    assert fig.axes[1].get_yscale() == "log"
    plt.close(fig)

    lim = ActuatorLimits(f_max=3.1, M_max=(4e-4, 1.0, 1.0))
    fig = hp.plot_inputs(run, limits=lim)
    np.testing.assert_array_equal(fig.axes[0].get_lines()[0].get_ydata(), run.u[:, 0])
    limit_lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "limit"]
    assert sorted(ln.get_ydata()[0] for ln in limit_lines) == [0.0, 3.1]
    assert sorted(ln.get_ydata()[0] for ln in fig.axes[1].get_lines() if ln.get_label() == "limit") == [-4e-4, 4e-4]
    assert max(run.u[:, 0]) > 3.1                                        # the plot shows it crossing
    plt.close(fig)
    fig = hp.plot_inputs(run)
    assert fig.axes[0].get_title(loc="right") == "no actuator limits in this run"
    assert not [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_label() == "limit"]
    plt.close(fig)

    fig = hp.plot_monitors(run)
    assert len(fig.axes) == 5                                            # N1, -p3, R33, -(p, Re3), tension
    np.testing.assert_allclose(fig.axes[1].get_lines()[0].get_ydata(), -run.x[:, 15])
    np.testing.assert_array_equal(fig.axes[4].get_lines()[0].get_ydata(), run.tension)
    for ax in fig.axes:
        v = ax.get_lines()[0].get_ydata()
        assert ax.get_title(loc="right").startswith(f"min {v.min():.4g} at t = ")
        assert ax.get_ylim()[0] < 0 < ax.get_ylim()[1]                   # the singular side is on the plot
    plt.close(fig)


def test_plots_of_a_simulation_result_in_process(model):
    """The helpers take a SimulationResult as it is: the reference from its outputs h, or given."""
    ref = hl.Waypoints(WAYPOINTS, total_time=8.0)
    ctrl = hl.HierarchicalController(model, ref)
    x0 = hl.quadload.flatness.reference_state(ref, 0.0, offset=(0.1, 0.0, 0.0))
    res = hl.simulate(model, ctrl, x0, t_end=9.0, t_eval=np.linspace(0, 9, 451))
    a = hp.as_run(res)
    b = hp.as_run(res, reference=ref)
    # x_L - h with h = x_L - x_d (the controller's reference evaluation, the C form or NumPy) against
    # x_d from Reference.derivatives: the spline's evaluation two ways and two subtractions, a few
    # operations on positions up to max|x_L| (FEW_OPS of it)
    tol = FEW_OPS * max(1.0, np.abs(res.x[:, 7:10]).max())
    np.testing.assert_allclose(a.reference[:, :3], b.reference[:, :3], atol=tol)
    assert a.waypoints is None and b.waypoints is not None
    fig = hp.plot_run(res, reference=ref)
    assert len(fig.axes) == 8 and fig.axes[0].name == "3d"
    _legend_clear_of_axes(fig)
    plt.close(fig)
    with pytest.raises(hl.InvalidInputError, match="result must be a SimulationResult or a hierlin.plots.Run"):
        hp.plot_run(np.zeros((3, 19)))


def test_paper_run_with_plot(tmp_path):
    out = _hierlin("simulate", "--period", "7", "--t-end", "1", "--out", tmp_path / "p", "--plot")
    assert out.returncode == 0, out.stderr
    for name in hp.PLOT_FILES:
        assert f"  {tmp_path / 'p' / name}\n" in out.stdout and (tmp_path / "p" / name).stat().st_size > 10_000
    no_out = _hierlin("simulate", "--plot")
    assert no_out.returncode == 2 and "--plot writes the plots into --out DIR" in no_out.stderr


def test_animation_frames_name_the_drone_and_draw_the_waypoints(run_dir, tmp_path, monkeypatch):
    from hierlin.studies import animate as anim

    closed = []
    real_close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (closed.append(fig), real_close(fig)))
    anim.animate_result_dir(run_dir[0], tmp_path / "a.gif", frames=4)
    fig = [f for f in closed if hasattr(f, "axes") and f.axes][0]
    ax = fig.axes[0]
    assert len(fig.legends) == 1 and ax.get_legend() is None
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(fig)                                   # closed: give it a canvas to measure on
    _legend_clear_of_axes(fig)
    assert "drone (rotor arms)" in labels and "waypoints" in labels
    wp = [ln for ln in ax.get_lines() if ln.get_label() == "waypoints"][0]
    np.testing.assert_allclose(np.column_stack(wp.get_data_3d()), WAYPOINTS)
    assert Image.open(tmp_path / "a.gif").n_frames == 4


@pytest.mark.parametrize("name", hp.__all__)
def test_public_plot_helpers_document_their_parameters(name):
    """hierlin.plots is public: its callables pass the package's numpydoc check, and none is
    titled as one of the paper's figures."""
    from test_docstrings import _documented, _params
    obj = getattr(hp, name)
    if not callable(obj):
        return
    names, _ = _documented(obj)
    assert (inspect.getdoc(obj) or "").strip() and not [p for p in _params(obj) if p not in names], name
    assert "Fig." not in (inspect.getdoc(obj) or "")


def test_html_animation_draws_the_waypoints(run_dir, tmp_path):
    pytest.importorskip("plotly")
    from hierlin.studies.animate import animate_result_dir
    page = animate_result_dir(run_dir[0], tmp_path / "a.html", frames=3)
    text = page.read_text()
    assert '"name":"waypoints"' in text.replace(" ", "") and '"name":"drone"' in text.replace(" ", "")


def _circle_run(offset=0.0, n=200):
    """A Run whose load goes round the 3 m circle at z = 1 (its reference), shifted by offset in x."""
    t = np.linspace(0.0, 2 * np.pi, n)
    ref = np.column_stack([3 * np.cos(t), 3 * np.sin(t), np.ones(n), np.zeros(n)])
    x = np.zeros((n, 19))
    x[:, 0] = 1.0
    x[:, 15] = -1.0
    x[:, 7:10] = ref[:, 0:3] + [offset, 0.0, 0.0]
    return hp.Run(t=t, x=x, u=np.zeros((n, 4)), reference=ref)


def test_plot_comparison_zooms_on_the_reference_and_floors_the_error(caplog):
    """A run 100 m off the reference: the top view stays on the reference and says who left
    it (with no matplotlib complaint about its equal aspect); a run exactly on it: its zero
    error is drawn at 1 nm, and the title says so."""
    fig = hp.plot_comparison({"exact": _circle_run(), "far": _circle_run(100.0)}, title="two runs")
    with caplog.at_level("WARNING", logger="matplotlib"):
        fig.canvas.draw()
    assert not caplog.records, [r.getMessage() for r in caplog.records]
    top, alt, err = fig.axes
    assert fig._suptitle.get_text() == "two runs"
    assert top.get_xlim()[1] < 20 and "far leaves the view" in top.get_title()
    assert "leave" not in alt.get_title()                  # the altitudes agree with the reference
    exact = [ln for ln in err.get_lines() if ln.get_label() == "exact"][0]
    # tol: not a bound: the error axis' floor (1 nm), where a zero error is drawn
    np.testing.assert_array_equal(exact.get_ydata(), 1e-9)
    assert "below 1 nm drawn at 1 nm" in err.get_title()
    far = [ln for ln in err.get_lines() if ln.get_label() == "far"][0]
    np.testing.assert_allclose(far.get_ydata(), 100.0)
    assert not any(ln.get_marker() == "X" for ax in fig.axes for ln in ax.get_lines())  # a Run never stopped
    _legend_clear_of_axes(fig)
    plt.close(fig)


@pytest.mark.parametrize("results, match", [
    ({}, "mapping of 1 to 10 labels to runs"),
    ([_circle_run()], "mapping of 1 to 10 labels to runs"),
    ({f"r{i}": _circle_run() for i in range(11)}, "got dict of 11"),
])
def test_plot_comparison_refuses_bad_results(results, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        hp.plot_comparison(results)


def test_plot_comparison_needs_a_reference():
    bare = hp.Run(**{**_circle_run().__dict__, "reference": None})
    with pytest.raises(hl.InvalidInputError, match=r"results\['bare'\] has no reference: pass reference="):
        hp.plot_comparison({"bare": bare})
