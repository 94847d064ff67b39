"""Scenario files say everything a run can do (issue #16 item 6): every shipped controller and
its options, actuator limits, noise, disturbances, CSV waypoints; certify, tune and codegen take
the same files; unknown keys name the file, the key and the valid keys."""

import json

import numpy as np
import pandas as pd
import pytest

import hierlin as hl
from hierlin.control.baselines import GeometricController, HoverLQR, SampledDataController
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.studies.factories import CONTROLLER_KINDS
from hierlin.studies.scenario import ScenarioError, load_scenario, run_scenario
from conftest import run_cli
from tolerances import roundoff

SADDLE = '[reference]\nkind = "saddle"\nperiod = 7.0\n[initial]\nstate = "reference"\n'


def _file(tmp_path, text, name="s.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def _cli(*argv, cwd=None):
    return run_cli(*argv, cwd=cwd)


CONTROLLERS = [
    ("hierarchical", 'gains = [[-1.0, -2.0], [-1, -4, -9, -11, -9, -4], [-1, -4, -9, -11, -9, -4], [-1, -2]]\n'
                     'condition_tol = 1e-8\n', hl.HierarchicalController,
     lambda c: np.allclose(c.gains[0], [-1, -2])),
    ("sampled-data", "substeps = 2\n", SampledDataController, lambda c: c.substeps == 2 and c.rate == 100.0),
    ("robust", "observer_bandwidth = 10.0\nintegral_window = 0.5\ncorrect = false\n", hl.RobustController,
     lambda c: c.design.observer_bandwidth == 10.0 and c.design.integral_window == (0.5,) * 4
     and not c.design.correct and c.rate == 100.0),
    ("geometric", "k_x = 1.5\nk_R = [0.02, 0.02, 0.01]\n", GeometricController,
     lambda c: c.k_x == 1.5 and np.allclose(c.k_R, [0.02, 0.02, 0.01])),
    ("hover-lqr-ff", "R = [1.0, 50.0, 50.0, 50.0]\n", HoverLQR, lambda c: c.feedforward),
    ("supervised", "margin = 0.25\nobserver_bandwidth = 10.0\nrecovery = \"geometric\"\n", hl.SupervisedController,
     lambda c: c.margin == 0.25 and c.primary.design.observer_bandwidth == 10.0 and c.rate == 100.0
     and type(c.recovery) is GeometricController),
    ("hover-lqr", "Q = [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]\n", HoverLQR,
     lambda c: not c.feedforward),
]


def test_every_shipped_controller_is_covered():
    assert sorted(k for k, *_ in CONTROLLERS) == sorted(CONTROLLER_KINDS)


@pytest.mark.parametrize("kind, options, cls, check", CONTROLLERS, ids=[c[0] for c in CONTROLLERS])
def test_controller_kind_and_options(kind, options, cls, check, tmp_path):
    f = _file(tmp_path, SADDLE + f'[controller]\nkind = "{kind}"\n{options}[plant]\ncontrol_rate = 100.0\n'
                                 '[run]\nt_end = 0.5\n')
    _, ctrl, _, kw = load_scenario(f).build()
    assert type(ctrl) is cls and check(ctrl)
    res = hl.fly(hl.QuadLoad(), ctrl, load_scenario(f).build()[2], **kw)
    assert res.ok, res.message


def test_hover_lqr_weights_change_the_gain(tmp_path):
    base = SADDLE + '[controller]\nkind = "hover-lqr"\n{}[run]\nt_end = 0.5\n'
    K0 = load_scenario(_file(tmp_path, base.format(""), "a.toml")).build()[1].K
    K1 = load_scenario(_file(tmp_path, base.format("R = [[1, 0, 0, 0], [0, 9, 0, 0], [0, 0, 9, 0], [0, 0, 0, 9]]\n"),
                                 "b.toml")).build()[1].K
    assert K0.shape == K1.shape and not np.allclose(K0, K1)


@pytest.mark.parametrize("text, match", [
    ('[controller]\nkind = "geometric"\ngains = "lqr"\n', r"kind = 'geometric' takes no gains; its keys are \['kind', 'k_x'"),
    ('[controller]\nkind = "hierarchical"\nk_x = 1.0\n', r"kind = 'hierarchical' takes no k_x; its keys are"),
    ('[controller]\nkind = "geometric"\nk_R = [1, 2]\n', r"\[controller\] k_R must be a positive number or a list of 3"),
    ('[controller]\nkind = "hover-lqr"\nR = [[1, 0], [0]]\n', r"\[controller\] R must be a list of numbers"),
    ('[controller]\nkind = "sampled-data"\nsubsteps = 0\n[plant]\ncontrol_rate = 100.0\n', "substeps must be a positive integer"),
    ('[limits]\nfmax = 6.0\n[plant]\ncontrol_rate = 100.0\n', r"unknown key 'fmax' in \[limits\] \(did you mean 'f_max'\?\); expected one of \['M_max', 'f_max', 'f_min'\]"),
    ('[noise]\nposition = -0.1\n[plant]\ncontrol_rate = 100.0\n', r"\[noise\] position must be a nonnegative"),
    ('[noise]\nposition = 0.1\nseed = 1.5\n[plant]\ncontrol_rate = 100.0\n', r"\[noise\] seed must be a nonnegative integer"),
    ('[disturbance]\nload = [1, 0]\n[plant]\ncontrol_rate = 100.0\n', r"\[disturbance\] load must be a list of 3 numbers"),
    ('[disturbance]\nwind = 1.0\n[plant]\ncontrol_rate = 100.0\n', r"unknown key 'wind' in \[disturbance\]; expected one of \['drone'"),
    ('[limits]\nf_max = 6.0\n', r"missing plant.control_rate \(Hz\): \[limits\] acts under sample-and-hold"),
    ('[noise]\nposition = 0.01\n', r"\[noise\] acts under sample-and-hold"),
    ('[limits]\nf_max = 1.0\nf_min = 2.0\n[plant]\ncontrol_rate = 100.0\n', r"\[limits\]: limits need f_max > f_min"),
])
def test_bad_keys_name_file_key_and_fix(text, match, tmp_path):
    f = _file(tmp_path, SADDLE + text + "[run]\nt_end = 0.5\n")
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(f).build()
    assert str(f) in str(err.value)


def test_limits_noise_and_disturbance_reach_the_run(tmp_path):
    rate = '[plant]\ncontrol_rate = 200.0\n[run]\nt_end = 3.0\n'
    files = {
        "plain": "",
        "limits": "[limits]\nf_max = 3.0\nM_max = [0.01, 0.01, 0.005]\n",
        "noise3": "[noise]\nposition = 0.002\nattitude = 0.001\nseed = 3\n",
        "noise3b": "[noise]\nposition = 0.002\nattitude = 0.001\nseed = 3\n",
        "noise4": "[noise]\nposition = 0.002\nattitude = 0.001\nseed = 4\n",
        "push": "[disturbance]\nload = [0.02, 0.0, 0.0]\ngust_drone = [0.0, 0.03, 0.0]\ngust_start = 1.0\n",
    }
    runs = {}
    for name, text in files.items():
        f = _file(tmp_path, '[reference]\nkind = "saddle"\nperiod = 7.0\n[initial]\nstate = "paper"\n' + text + rate,
                  f"{name}.toml")
        sc = load_scenario(f)
        kw = sc.simulate_options()
        runs[name] = (run_scenario(f, tmp_path / name, csv=True), kw)
    kw = runs["limits"][1]
    assert kw["limits"] == ActuatorLimits(f_max=3.0, M_max=(0.01, 0.01, 0.005))
    assert "noise" not in kw and "disturbance" not in kw
    assert runs["noise3"][1]["noise"] == MeasurementNoise(position=0.002, attitude=0.001, seed=3)
    assert runs["push"][1]["disturbance"] == Disturbance(load=(0.02, 0.0, 0.0), gust_drone=(0.0, 0.03, 0.0),
                                                         gust_start=1.0)
    d = pd.read_csv(tmp_path / "limits" / "result.csv")
    # tol: exact: the limits clip (min/max, np.clip), the CSV holds repr's round-trip digits, and pandas parses
    # them to within an ulp (4.4e-16 of 3.0); 1e-12 = 2000 ulp of 3 leaves the parser room
    assert d["f"].max() <= 3.0 + 1e-12 and d["M1"].abs().max() <= 0.01 + 1e-12
    assert pd.read_csv(tmp_path / "plain" / "result.csv")["f"].max() > 3.0  # the limit is active
    x = {k: r.x for k, (r, _) in runs.items()}
    np.testing.assert_array_equal(x["noise3"], x["noise3b"])  # seeded
    assert not np.array_equal(x["noise3"], x["noise4"]) and not np.array_equal(x["noise3"], x["plain"])
    assert np.abs(x["push"][:, 7] - x["plain"][:, 7]).max() > 1e-3
    meta = json.loads((tmp_path / "push" / "result.json").read_text())
    assert runs["push"][0].ok and "Disturbance(load=(0.02, 0.0, 0.0)" in meta["settings"]["disturbance"]


def test_csv_waypoints_by_file(tmp_path):
    (tmp_path / "paths").mkdir()
    (tmp_path / "paths" / "wp.csv").write_text("x,y,z\n0,0,0\n1,0.5,0.5\n2,0,0.5\n")
    f = _file(tmp_path, '[reference]\nkind = "waypoints"\nfile = "paths/wp.csv"\ntotal_time = 6.0\n'
                        '[initial]\nstate = "reference"\n[run]\nt_end = 7.0\n')
    sc = load_scenario(f)
    ref = sc.reference()
    # at t = 0 the first coefficient (the waypoint, exact); at t = 6 the last piece's coefficients summed by
    # Horner at tau = 1: their rounding from the solve and Horner's 2 per coefficient, on the sum of their
    # sizes (degree 13 for r = 7: sum |c| = 1e3 for values of 2 m, 1.5e-11)
    last = np.asarray(ref._stack)[:3, -1, :]
    knot_tol = roundoff(3 * last.shape[-1], scale=float(np.abs(last).sum(axis=-1).max()))
    np.testing.assert_allclose(ref(np.array([0.0, 6.0]))[:, 0:3], [[0, 0, 0], [2, 0, 0.5]], atol=knot_tol)
    assert sc.data["reference"]["file"] == str((tmp_path / "paths" / "wp.csv").resolve())
    p = _cli("simulate", f, "--out", tmp_path / "o", cwd=tmp_path / "paths")  # relative to the file, not the cwd
    assert p.returncode == 0, p.stderr
    (tmp_path / "paths" / "bad.csv").write_text("x,y,z\n0,0,0\n1,nan,0\n")
    for text, match in [
        ('file = "missing.csv"\n', r"\[reference\] file = 'missing.csv': waypoint file .*missing.csv does not exist"),
        ('file = "paths/bad.csv"\n', r"\[reference\] file = 'paths/bad.csv'"),
        ('file = "paths/wp.csv"\npoints = [[0, 0, 0], [1, 0, 0]]\n', r"file gives the waypoints; drop points"),
    ]:
        g = _file(tmp_path, f'[reference]\nkind = "waypoints"\n{text}total_time = 6.0\n[run]\nt_end = 1.0\n', "b.toml")
        with pytest.raises(ScenarioError, match=match):
            load_scenario(g)
    g = _file(tmp_path, '[reference]\nkind = "saddle"\nfile = "paths/wp.csv"\n[run]\nt_end = 1.0\n', "c.toml")
    with pytest.raises(ScenarioError, match='file is a waypoint file, for kind = "waypoints" only'):
        load_scenario(g)


def test_certify_tune_and_codegen_take_a_scenario(tmp_path):
    # (m_L = 0.13: the heavier vehicle of test_robust's true model, whose kernel the suite builds once)
    f = _file(tmp_path, '[vehicle]\nm_L = 0.13\n' + SADDLE + '[plant]\ncontrol_rate = 200.0\n'
                        '[limits]\nf_max = 4.0\n[run]\nt_end = 7.0\n')
    p = _cli("certify", f, "--no-search")
    assert p.returncode == 0, p.stderr
    assert "from this start (on the reference), NOT FLYABLE within the limits" in p.stdout
    assert "thrust f [N] above f_max" in p.stdout
    cert = hl.certify(hl.Saddle(7.0), params=hl.QuadLoadParams(m_L=0.13), search=False)
    assert f"peak thrust {cert.reference['max_thrust']:.4g} N" in p.stdout  # the file's vehicle is certified
    assert f"peak thrust {hl.certify(hl.Saddle(7.0), search=False).reference['max_thrust']:.4g} N" not in p.stdout
    p = _cli("certify", f, "--period", "6")
    assert p.returncode == 2 and "--period does not apply to the scenario file" in p.stderr
    p = _cli("certify", f, "--f-max", "5")
    assert p.returncode == 2 and "sets [limits]" in p.stderr
    out = tmp_path / "c"
    p = _cli("codegen", f, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "Saddle(period=7.0" in p.stdout and p.stdout.splitlines()[-2:] == [f"  {out / 'hierlin.c'}",
                                                                            f"  {out / 'hierlin.h'}"]
    assert _cli("codegen", "--period", "7", "--out", tmp_path / "d").returncode == 0
    assert (out / "hierlin.c").read_text() != (tmp_path / "d" / "hierlin.c").read_text()  # the file's vehicle
    g = _file(tmp_path, SADDLE + '[controller]\nkind = "geometric"\n[run]\nt_end = 1.0\n', "g.toml")
    p = _cli("codegen", g, "--out", tmp_path / "g")
    assert p.returncode == 2 and "codegen writes the hierarchical law" in p.stderr
    p = _cli("codegen", f, "--out", tmp_path / "h", "--period", "6")
    assert p.returncode == 2 and "do not apply to a scenario file" in p.stderr
    p = _cli("tune", f, "--speeds", "1", "--no-confirm")
    assert p.returncode == 0, p.stderr
    assert "f_max" in p.stdout or "thrust" in p.stdout


def test_robust_law_takes_the_loops_delay_and_limits(tmp_path):
    """[plant] delay and [limits] are the robust law's too (it predicts through them), with its
    filter options; the CLI flies the file without a warning and with the undelayed accuracy."""
    f = _file(tmp_path, SADDLE + '[controller]\nkind = "robust"\nobserver_bandwidth = 20.0\nmeasurement_filter = 4.0\n'
                                 'correction_bandwidth = 30.0\nintegral_poles = [-1.0, -1.0, -1.0, -1.0]\n'
                                 '[plant]\ncontrol_rate = 100.0\ndelay = 0.02\n[limits]\nf_max = 8.0\n'
                                 '[run]\nt_end = 1.0\n')
    _, ctrl, _, kw = load_scenario(f).build()
    d = ctrl.design
    assert d.delay_periods == 2 and ctrl.limits == ActuatorLimits(f_max=8.0) == kw["limits"]
    assert d.measurement_filter == 4.0 and d.correction_bandwidth == 30.0
    r = _cli("simulate", f, "--out", tmp_path / "out", "-q")
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr, r.stderr


def test_supervised_robust_primary_takes_the_loops_delay_and_limits(tmp_path):
    """With a robust primary the file's [plant] delay and [limits] are the primary's (it
    predicts through them) and the limits the capture test's."""
    f = _file(tmp_path, SADDLE + '[controller]\nkind = "supervised"\n[plant]\ncontrol_rate = 100.0\ndelay = 0.02\n'
                                 '[limits]\nf_max = 8.0\n[run]\nt_end = 0.5\n')
    _, ctrl, _, kw = load_scenario(f).build()
    lim = ActuatorLimits(f_max=8.0)
    assert ctrl.primary.design.delay_periods == 2 and ctrl.primary.limits == lim == ctrl.limits == kw["limits"]
