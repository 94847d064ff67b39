"""Plausible mistakes (issue #16 item 7): a value in the wrong unit warns
(:class:`hierlin.errors.PlausibilityWarning`) naming the argument, the value and the likely fix;
a bad value in a waypoint CSV is refused naming the file, the line and the column. The library
through warnings, the command line in process (``conftest.run_cli``)."""
import warnings

import numpy as np
import pytest

import hierlin as hl
from hierlin.references.trajectories import MAX_PLAUSIBLE_YAW_RATE, load_waypoints
from conftest import run_cli


def _plausibility(fn):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        value = fn()
    return value, [str(w.message) for w in caught if issubclass(w.category, hl.PlausibilityWarning)]


@pytest.mark.parametrize("kwargs, fix", [
    (dict(m_L=100.0), r"m_L / m_B \(load 100 kg on a 0.2 kg drone\) = 500 .*if m_L is in grams, pass m_L = 0.1 \(kg\)"),
    (dict(m_L=100.0, m_B=0.05), r"= 2000 .*if m_L is in grams, pass m_L = 0.1 \(kg\)"),
    (dict(m_L=10.0, m_B=0.001, J_B=(1e-6, 1e-6, 2e-6)), r"= 10000 .*the drone could not lift it: check both masses"),
    (dict(l=1000.0), r"l \(m\) = 1000 .*if l is in mm, pass l = 1 \(m\)"),
    (dict(l=5e4), r"l \(m\) = 50000 .*if l is in mm, pass l = 50 \(m\)"),
    (dict(l=1e6), r"l \(m\) = 1e\+06 .*if l is in cm, pass l = 10000 \(m\)"),
    (dict(m_B=2000.0, m_L=1000.0, J_B=(200.0, 200.0, 400.0)), r"m_B \(kg\) = 2000 .*if m_B is in grams, pass m_B = 2 \(kg\)"),
    (dict(g=981.0), r"g \(m/s\^2\) = 981 .*9.81 on Earth"),
])
def test_unit_slips_in_the_vehicle_warn_with_the_fix(kwargs, fix):
    import re

    params, messages = _plausibility(lambda: hl.QuadLoadParams(**kwargs))
    assert any(re.search(fix, m) for m in messages), messages
    assert all(m.startswith("QuadLoadParams: ") for m in messages)
    assert params.m_L == kwargs.get("m_L", 0.1)     # allowed: a warning, not an error


def test_the_paper_vehicle_does_not_warn():
    _, messages = _plausibility(hl.QuadLoadParams)
    assert messages == []


def test_a_yaw_that_turns_too_fast_warns():
    """A yaw step of 3 rad within 0.5 s peaks near 14 rad/s (more than a turn per second): a
    warning naming the rate, the time, the segment and the fix; the same step over 5 s (about
    1.4 rad/s) passes, and so does a path without a yaw column."""
    fast, messages = _plausibility(lambda: hl.Waypoints([[0, 0, 0, 0], [1, 0, 0, 3], [2, 0, 0, 0]], times=[0, 0.5, 1]))
    assert len(messages) == 1, messages
    m = messages[0]
    assert "Waypoints: the yaw turns at up to" in m and "between points[0] (t = 0 s) and points[1] (t = 0.5 s)" in m
    assert "numpy.radians" in m and "rad/s" in m
    peak = float(m.split("up to ")[1].split(" rad/s")[0])
    t = np.linspace(0, 1, 20001)
    true_peak = np.abs(fast.derivatives(t, 1)[:, 1, 3]).max()
    assert peak == pytest.approx(true_peak, rel=2e-2) and peak > MAX_PLAUSIBLE_YAW_RATE
    _, calm = _plausibility(lambda: hl.Waypoints([[0, 0, 0, 0], [1, 0, 0, 3], [2, 0, 0, 0]], times=[0, 5, 10]))
    assert calm == []
    _, flat = _plausibility(lambda: hl.Waypoints([[0, 0, 0], [1, 0, 0]], times=[0, 0.01]))
    assert flat == []
    _, rescaled = _plausibility(lambda: fast.with_total_time(0.5))  # the certificate's search scales on purpose
    assert rescaled == []


@pytest.mark.parametrize("make", [lambda: hl.Circle(yaw=90.0), lambda: hl.Hover(yaw=-180), lambda:
                                  hl.Step((0, 0, 0), (1, 0, 0), yaw=360.0)])
def test_a_constant_yaw_in_degrees_is_refused(make):
    with pytest.raises(hl.InvalidInputError, match=r"yaw = -?\d+(\.0)? is more than a full turn.*math.radians"):
        make()


def _cli(*argv, cwd):
    return run_cli(*argv, cwd=cwd)


def test_the_command_line_shows_each_warning_once_as_one_line(tmp_path):
    """A scenario with m_L = 100 and l = 1000 (grams and millimetres): one line per slip on stderr,
    ``hierlin: warning: ...`` with the fix, not Python's two-line display with the source; the run
    goes on."""
    from pathlib import Path

    text = (Path(__file__).parent.parent / "examples" / "paper.toml").read_text()
    text = text.replace("m_L = 0.1", "m_L = 100.0").replace("l = 1.0", "l = 1000.0").replace("t_end = 21.0", "t_end = 1.0")
    # the law on the Python backend: this vehicle's kernel would be compiled for this test alone
    text = text.replace('gains = "lqr"', 'gains = "lqr"\nbackend = "python"')
    assert "m_L = 100.0" in text and "l = 1000.0" in text and 'backend = "python"' in text
    (tmp_path / "grams.toml").write_text(text)
    proc = _cli("simulate", "grams.toml", "--out", "run", "--quiet", cwd=tmp_path)
    lines = proc.stderr.splitlines()
    assert [ln for ln in lines if "m_L = 0.1 (kg)" in ln] == [ln for ln in lines if "m_L / m_B" in ln]
    assert len([ln for ln in lines if "if m_L is in grams, pass m_L = 0.1 (kg)" in ln]) == 1, proc.stderr
    assert len([ln for ln in lines if "if l is in mm, pass l = 1 (m)" in ln]) == 1, proc.stderr
    assert all(ln.startswith("hierlin: warning: QuadLoadParams: ") for ln in lines), proc.stderr
    assert proc.returncode in (0, 1), proc.stderr


def test_the_command_line_names_file_line_and_column(tmp_path):
    (tmp_path / "w.csv").write_text("x,y,z\n0,0,0\n# a comment\n1,nan,0\n2,1,1\n")
    proc = _cli("certify", "w.csv", "--no-search", cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("hierlin: error: w.csv: line 4, column 2 (y): 'nan' is not finite; every waypoint "
                                   "value must be a finite number (m): fill in the value or remove the row")
    (tmp_path / "w.csv").write_text("x,y,z\n0,0,0\n1,0\n")
    proc = _cli("certify", "w.csv", "--no-search", cwd=tmp_path)
    assert proc.returncode == 2 and "w.csv: line 3 has 2 values" in proc.stderr and "column 3 (z) is missing" in proc.stderr
    (tmp_path / "w.csv").write_text("x,y,z,psi,t\n0,0,0,0,0\n1,0,0,3,0.5\n2,0,0,0,1\n")
    proc = _cli("certify", "w.csv", "--no-search", cwd=tmp_path)
    assert proc.returncode in (0, 1)
    assert proc.stderr.count("hierlin: warning: Waypoints: the yaw turns at up to") == 1, proc.stderr


def test_load_waypoints_line_numbers_count_comments_and_blank_lines(tmp_path):
    f = tmp_path / "w.csv"
    f.write_text("# path\n\nx,y,z\n0,0,0\n\n1,inf,0\n")
    with pytest.raises(hl.InvalidInputError, match=r"w.csv: line 6, column 2 \(y\): 'inf' is not finite"):
        load_waypoints(f)
