"""Readable results (issue #16 item 3): the terminal shows the status and the key metrics and
ends with the files written; result.csv has named columns with the reference and the errors;
result.json holds the metrics; the Monte Carlo table is tidy. Every table is loaded with pandas."""

import json

import numpy as np
import pandas as pd
import pytest

import hierlin as hl
from hierlin.quadload.model import INPUT_NAMES, STATE_NAMES
from hierlin.sim import result as result_mod
from hierlin.sim.result import ERROR_COLUMNS, REFERENCE_COLUMNS, result_columns, result_metrics
from conftest import run_cli
from tolerances import FEW_OPS, roundoff

SCENARIO = """
[reference]
kind = "saddle"
period = 7.0
[initial]
state = "reference"
offset = [0.1, 0.0, 0.0]
[run]
t_end = 14.0
dt = 0.01
"""


def _cli(*argv):
    return run_cli(*argv)


def _wrote(stdout):
    lines = stdout.splitlines()
    k = lines.index("wrote:")
    return [line.strip() for line in lines[k + 1:]]


def test_scenario_run_prints_metrics_and_writes_named_columns(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIO)
    p = _cli("simulate", f, "--out", tmp_path / "o", "--csv")
    assert p.returncode == 0, p.stderr
    assert "status            completed" in p.stdout
    assert "over the last period (t in [7, 14] s)" in p.stdout and "min tension" in p.stdout
    assert "min |det beta2|" in p.stdout
    files = _wrote(p.stdout)  # the last lines: every file written, and nothing after them
    expected = ["result.npz", "result.json", "result.csv"] + (["result.parquet"] if result_mod.parquet_available()
                                                              else [])
    assert [f.rsplit("/", 1)[-1] for f in files] == expected
    assert sorted(x.name for x in (tmp_path / "o").iterdir()) == sorted(expected)

    d = pd.read_csv(tmp_path / "o" / "result.csv")
    assert list(d.columns[:24]) == ["t", *STATE_NAMES, *INPUT_NAMES]
    assert set(REFERENCE_COLUMNS + ERROR_COLUMNS + ("psi", "x_B1", "tension", "beta1", "det_beta2")) <= set(d.columns)
    assert all(dtype == np.float64 for dtype in d.dtypes) and len(d) == 1401
    # the reference and the errors are what they say: the columns round-trip exactly (shortest round-trip
    # text, checked below for the states), the reference is the same call (Reference.derivatives(t, 0))
    # on the same times, and e_x, e_z, x_B3 are one subtraction (and a product by l = 1.0, exact) of the
    # same doubles, correctly rounded on every machine: equal bits
    ref = hl.Saddle(7.0)
    r = ref(d["t"].to_numpy())
    np.testing.assert_array_equal(d[["x_d", "y_d", "z_d", "psi_d"]].to_numpy(), r)
    np.testing.assert_array_equal(d["e_x"], d["x_L1"] - d["x_d"])
    np.testing.assert_array_equal(d["e_z"], d["x_L3"] - d["z_d"])
    np.testing.assert_array_equal(d["x_B3"], d["x_L3"] - 1.0 * d["p3"])
    with np.load(tmp_path / "o" / "result.npz") as z:
        np.testing.assert_array_equal(d[list(STATE_NAMES)].to_numpy(), z["x"])  # shortest round-trip text
        np.testing.assert_array_equal(d["tension"].to_numpy(), z["tension"])
    # the JSON's metrics, recomputed from the table
    meta = json.loads((tmp_path / "o" / "result.json").read_text())
    m = meta["metrics"]
    last = d[d["t"] >= 7.0]
    err = np.sqrt(last["e_x"] ** 2 + last["e_y"] ** 2 + last["e_z"] ** 2)
    assert m["error_window_kind"] == "last period" and m["error_window"] == [7.0, 14.0]
    # the error's few operations a sample, by pandas here and NumPy there: FEW_OPS relative; the mean of
    # its squares summed in another order (pandas may use bottleneck) over the window: roundoff(n) more;
    # a min or max picks one of the same exact floats (the JSON's repr round-trips): equal
    assert m["max_error_m"] == pytest.approx(err.max(), rel=FEW_OPS)
    assert m["rms_error_m"] == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=FEW_OPS + roundoff(len(err)))
    assert m["min_tension_N"] == d["tension"].min()
    assert m["max_thrust_N"] == d["f"].max()
    assert m["min_abs_det_beta2"] == d["det_beta2"].abs().min()
    assert meta["columns"] == list(d.columns) and meta["settings"]["state_names"] == list(STATE_NAMES)
    assert f"{m['max_error_m']:.4g} m" in p.stdout


def test_paper_simulate_prints_metrics_and_csv(tmp_path):
    p = _cli("simulate", "--period", "7", "--t-end", "7", "--out", tmp_path, "--csv")
    assert p.returncode == 0, p.stderr
    assert "load error        max" in p.stdout and "over the last period (t in [0, 7] s)" in p.stdout
    assert [f.rsplit("/", 1)[-1] for f in _wrote(p.stdout)][:2] == ["simulate.json", "result.csv"]
    d = pd.read_csv(tmp_path / "result.csv")
    assert d["t"].iloc[-1] == 7.0 and d["e_x"].iloc[0] == pytest.approx(-3.0)  # eq. 18: x_L = 0, x_d = 3
    s = json.loads((tmp_path / "simulate.json").read_text())
    # the error's few operations a sample, by pandas here and NumPy there: FEW_OPS relative
    assert s["metrics"]["max_error_m"] == pytest.approx(np.sqrt(d.e_x**2 + d.e_y**2 + d.e_z**2).max(), rel=FEW_OPS)


def test_a_baseline_and_a_short_run_have_the_columns_they_can_have():
    m = hl.QuadLoad()
    ref = hl.Circle(8.0)
    geo = hl.GeometricController(m, ref)
    res = hl.simulate(m, geo, hl.paper_initial_state(), 2.0)
    cols = result_columns(res, ref)
    assert "beta1" not in cols and "h_minus_L1" not in cols and "e_psi" in cols
    met = result_metrics(res, ref)
    assert met["error_window_kind"] == "whole run" and met["min_beta1"] is None  # 2 s < one period
    assert met["max_error_m"] == pytest.approx(np.sqrt(cols["e_x"]**2 + cols["e_y"]**2 + cols["e_z"]**2).max())
    assert result_columns(res).keys() >= {"t", "f"} and "x_d" not in result_columns(res)


def test_parquet_only_where_pyarrow_is(tmp_path, monkeypatch):
    m = hl.QuadLoad()
    ref = hl.Saddle(7.0)
    res = hl.simulate(m, hl.HierarchicalController(m, ref), hl.paper_initial_state(), 0.5)
    monkeypatch.setattr(result_mod, "parquet_available", lambda: False)
    assert [p.name for p in result_mod.write_result_tables(res, tmp_path, ref)] == ["result.csv"]
    with pytest.raises(hl.InvalidInputError, match="pip install pyarrow"):
        result_mod.write_result_tables(res, tmp_path, ref, parquet=True)
    monkeypatch.undo()
    if result_mod.parquet_available():  # the optional extra hierlin[parquet]
        files = result_mod.write_result_tables(res, tmp_path, ref)
        pd.testing.assert_frame_equal(pd.read_parquet(files[1]), pd.read_csv(files[0]))


def test_montecarlo_table_is_tidy(tmp_path):
    p = _cli("montecarlo", "--n", "3", "--t-end", "1", "--rate", "100", "--executor", "serial", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    assert _wrote(p.stdout)[0].endswith("montecarlo.csv")
    d = pd.read_csv(tmp_path / "montecarlo.csv")
    from hierlin.studies.montecarlo import TABLE_COLUMNS

    assert tuple(d.columns) == TABLE_COLUMNS and len(d) == 3 and list(d["i"]) == [0, 1, 2]
    numeric = [c for c in TABLE_COLUMNS if c != "status"]
    assert all(np.issubdtype(d[c].dtype, np.number) for c in numeric)  # no JSON text in a cell
    assert set(d["status"]) <= {s.value for s in hl.Status}
    stream_free = (tmp_path / "montecarlo.csv").read_text()
    assert "[" not in stream_free and "{" not in stream_free


def test_own_system_table_uses_its_names():
    sys_ = hl.ControlAffineSystem.from_fields("double integrator", ["p", "v"], ["a"], lambda x: ([x[1], 0], [[0, 1]]))
    lin = hl.linearize(sys_, [hl.Layer((sys_.states[0] - hl.signal("x_d"),), ("a",))])
    ref = hl.Step((0, 0, 0), (1, 0, 0), t0=0.0, duration=2.0)
    res = hl.simulate(sys_, hl.LinearizingController(lin, ref), [0.0, 0.0], 4.0)
    cols = result_columns(res, ref)
    assert list(cols) == ["t", "p", "v", "a", "det_layer1", "h_minus_L1"]  # no quad-load columns
    met = result_metrics(res, ref)
    assert met["max_error_m"] is None and met["max_abs_h_minus_L"] == [pytest.approx(np.abs(cols["h_minus_L1"]).max())]


def test_montecarlo_parquet_equals_its_csv(tmp_path):
    """Where pyarrow is installed (hierlin[parquet]) the Monte Carlo table is also Parquet, the same
    table; without it only the CSV is written."""
    p = _cli("montecarlo", "--n", "2", "--t-end", "0.5", "--rate", "100", "--executor", "serial", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    names = [f.rsplit("/", 1)[-1] for f in _wrote(p.stdout)]
    if not result_mod.parquet_available():
        assert names == ["montecarlo.csv"]
        return
    assert names == ["montecarlo.csv", "montecarlo.parquet"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "montecarlo.parquet"),
                                  pd.read_csv(tmp_path / "montecarlo.csv"), check_dtype=False)
