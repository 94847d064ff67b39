"""examples/vehicle_study.py (the numbers of docs/vehicle.md) runs headless and prints its tables
(short flights here)."""
import contextlib
import functools
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args):
    """The example's command line (its main(argv)) in process; what it prints."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        _module().main(list(args))
    return buf.getvalue()


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_vehicle_study")


@pytest.fixture(scope="module")
def wind_csvs(tmp_path_factory):
    """Per-flight CSVs of the wind study (in process): seeds 0 and 1 in one run, seed 1 alone in
    another; (the first's path, the second's, the first run's printed table)."""
    d = tmp_path_factory.mktemp("wind")
    a, b = d / "a.csv", d / "b.csv"
    text = _run("wind", "--severity", "light", "--flights", "2", "--t-end", "0.5", "--csv", str(a))
    _run("wind", "--severity", "light", "--flights", "1", "--first-seed", "1", "--t-end", "0.5", "--csv", str(b))
    return a, b, text


def test_the_example_runs_as_a_script(wind_csvs):
    """The one run as a user starts it (python examples/vehicle_study.py ...), in a subprocess:
    its summary of the wind study's CSVs (the flights themselves are flown in process below)."""
    a, b, _ = wind_csvs
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_study.py"), "summarize", str(a), str(b)],
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr
    assert list(_table(out.stdout)["flights"]) == [3, 3, 3]


def _table(text):
    rows = [ln for ln in text.splitlines() if ln.startswith("|") and not ln.startswith("|---")]
    df = pd.read_csv(io.StringIO("\n".join(ln.strip().strip("|") for ln in rows)), sep="|", skipinitialspace=True)
    df.columns = [c.strip() for c in df.columns]
    return df


def test_wind_study_table(wind_csvs):
    a, b, text = wind_csvs
    df = _table(text)
    assert list(df["controller"].str.strip()) == ["robust", "robust + estimate", "geometric"]
    assert list(df["completed"].str.strip()) == ["2/2", "2/2", "2/2"]
    assert (df["mean max [m]"] >= df["mean RMS [m]"]).all() and (df["mean RMS [m]"] > 0).all()
    flights = pd.read_csv(a)
    assert list(flights["seed"]) == [0, 1] * 3 and (flights["status"] == "COMPLETED").all()
    # split by seeds and summarized: the same flights as one run of both
    again = pd.read_csv(b)
    np.testing.assert_array_equal(again["max_error_m"], flights[flights["seed"] == 1]["max_error_m"])
    both = _table(_run("summarize", str(a), str(b)))
    assert list(both["flights"]) == [3, 3, 3]


def test_rotor_study_table():
    text = _run("rotors", "--t-end", "0.5")
    df = _table(text)
    assert len(df) == 6
    cert = df["certificate"].str.strip()
    assert cert.iloc[1].startswith("NOT FLYABLE: rotor") and cert.iloc[5] == "FLYABLE"
    assert "FLYABLE within 1.5 x hover rotor thrust: 8.5," in text


@functools.lru_cache(maxsize=1)
def _module():
    import importlib.util
    spec = importlib.util.spec_from_file_location("vehicle_study", ROOT / "examples" / "vehicle_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rotor_figure_shows_the_saturation():
    fig = _module().rotor_figure(t_end=4.0)
    top, bottom = fig.axes
    assert top.get_title().startswith("rotor limits 1.5 x hover: SINGULAR")  # beta1 at 3.57 s
    assert bottom.get_title() == "rotor limits 2 x hover: COMPLETED at t = 4.00 s"
    for ax, ratio in ((top, 1.5), (bottom, 2.0)):
        lines = ax.get_lines()
        assert len(lines) == 6  # four rotors, the reference's largest, t_max
        t_max = lines[5].get_ydata()[0]
        # tol: ratio (m_B + m_L) g / 4 against ratio 0.3 g / 4: m_B + m_L = 0.30000000000000004 and 3 products,
        # 4 roundings: 4 eps / 2 = 4.4e-16 relative
        assert t_max == pytest.approx(ratio * 0.3 * 9.81 / 4, rel=1e-12)
        rotors = np.concatenate([ln.get_ydata() for ln in lines[:4]])
        # tol: RK4 of the first-order motor (tau = 0.02 s, substeps of 1 ms: R(h / tau) in (0, 1)) toward a command
        # clipped at t_max does not overshoot; its ~10 operations round at 10 eps t_max = 1.6e-15. 1e-9 kept: far
        # inside the 1e-3 band below
        assert rotors.max() <= t_max + 1e-9
        if ratio == 1.5:  # the reference asks for more than t_max; the rotors sit at it
            assert lines[4].get_ydata().max() > 1.2 and rotors.max() > t_max - 1e-3


def test_dryden_figure_lines():
    fig = _module().dryden_figure(duration=500.0)
    (ax,) = fig.axes
    lines = ax.get_lines()
    assert [ln.get_label() for ln in lines] == [f"{c}: {k}" for c in "uvw" for k in ("generated (Welch)", "MIL-F-8785C")]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
