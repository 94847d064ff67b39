import json

import numpy as np
import pytest

import hierlin as hl
from hierlin.cli import main
from hierlin.studies.reproduce import OUTPUT_FILES
from tolerances import LAW_CONDITION, LAW_ROUNDOFF, ode_bound


@pytest.fixture(scope="module")
def reproduced(reproduced):
    """The suite's one reproduce run (conftest.reproduced): its folder."""
    return reproduced[0]


@pytest.mark.xdist_group("reproduce")
def test_every_file_is_written(reproduced):
    for name in OUTPUT_FILES:
        assert (reproduced / name).stat().st_size > 0, name
    with np.load(reproduced / "fig7.npz") as data:
        assert data["h"].shape == (2101, 4)


@pytest.mark.xdist_group("reproduce")
def test_summary_holds_the_papers_values(reproduced):
    s = json.loads((reproduced / "summary.json").read_text())
    np.testing.assert_allclose(s["gains"]["F1"], [-1, -1.7], atol=0.05)
    np.testing.assert_allclose(s["gains"]["F2"], [-1, -4.4, -9.1, -11.4, -9.1, -4.4], atol=0.05)
    np.testing.assert_allclose(s["xi0"]["xi1"], [-4, 0], atol=0.05)
    np.testing.assert_allclose(s["xi0"]["xi2"], [-3, 0, 2.4, 0, -1.9, 0], atol=0.05)
    np.testing.assert_allclose(s["xi0"]["xi3"], [0, -2.7, 0, 2.2, 0, -1.7], atol=0.05)
    # The run's own integration bound (tolerances.ode_bound): its rtol, atol and accepted steps from the
    # summary, its largest state entry from the same run flown again (the files keep the last period
    # only; max|x| = 4.4, v_L3 in the first period): 456 steps (1e-12 + 1e-10 4.4) = 2e-7. The linear
    # responses L and the analytic state are exact up to their own evaluation (LAW_ROUNDOFF).
    model = hl.QuadLoad()
    again = hl.simulate(model, hl.HierarchicalController(model, hl.Saddle(7.0)), hl.paper_initial_state(), t_end=21.0)
    assert again.n_steps == s["run"]["n_steps"] and again.settings["rtol"] == s["run"]["settings"]["rtol"]
    x_scale = float(np.abs(again.x).max())
    settings = s["run"]["settings"]
    bound = ode_bound(settings["rtol"], settings["atol"], s["run"]["n_steps"], x_scale) + LAW_ROUNDOFF * max(1.0, x_scale)
    # h = (x_L, psi): x_L's error itself; psi's at most 2 |dq| with |q| <= 1, within rtol max|x| (4.4 rtol)
    assert max(s["max_abs_h_minus_L"].values()) <= bound
    # | |q| - 1 | <= |dq| <= 2 max|dq_i|; | |p| - 1 | <= sqrt(3) max|dp_i|; |(p, omega)| <= sqrt(3) (1 + max|omega|) bound
    omega = float(np.abs(again.x[:, 16:19]).max())
    assert max(s["norm_drift"].values()) <= 2 * (1 + omega) * bound
    assert s["min_beta1"] > 0 and s["min_det_beta2"] > 0
    assert s["max_abs_x_sim_minus_x_analytic"] <= bound
    # the law carries a state's error into u at up to LAW_CONDITION (conftest.assert_same_run), plus its own rounding
    assert s["max_abs_u_sim_minus_u_analytic"] <= LAW_CONDITION * bound + LAW_ROUNDOFF * max(1.0, float(np.abs(again.u).max()))
    sweep = {r["T"]: r for r in s["sweep"]}
    assert not sweep[5.0]["regular"] and all(sweep[T]["regular"] for T in (6.0, 6.5, 7.0))
    assert s["free_fall_bound_T_star_s"] == pytest.approx(5.674, abs=1e-3)
    assert s["free_fall_bound_T_star_s"] < s["critical_period_s"] < 6.0
    assert s["critical_condition"] == "R33"
    assert s["run"]["settings"]["rtol"] == 1e-10  # tol: not a bound: the run's rtol setting (DOP853, 1e-10) read back
    assert s["hierlin_version"] == hl.__version__


@pytest.mark.xdist_group("reproduce")
def test_existing_files_need_force(reproduced, capsys):
    assert main(["reproduce", "--out", str(reproduced)]) == 2
    assert "--force" in capsys.readouterr().err


def test_cli_simulate(tmp_path, capsys):
    assert main(["simulate", "--period", "7", "--t-end", "2", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "relative degrees  ((2,), (6, 6, 2))" in out
    s = json.loads((tmp_path / "simulate.json").read_text())
    assert s["status"] == "completed" and s["t_end"] == 2.0


@pytest.mark.xdist_group("reproduce")
def test_a_failing_rerun_leaves_the_old_folder_whole(reproduced, tmp_path, monkeypatch):
    """``reproduce --force`` writes into a hidden folder beside the output and swaps it in at
    the end: a run that fails after writing figures 2 and 3 changes nothing (before, the new
    fig2/fig3 sat beside the old rest, a mix that looked complete)."""
    import shutil

    import hierlin.studies.reproduce as rp

    out = tmp_path / "out"
    shutil.copytree(reproduced, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    stages = []

    def fail(*args, **kwargs):
        stages.extend(sorted(f.name for f in p.iterdir()) for p in tmp_path.iterdir()
                      if p.name.startswith(".out.stage."))
        raise RuntimeError("the sweep failed")

    monkeypatch.setattr(rp, "period_sweep", fail)
    with pytest.raises(RuntimeError, match="the sweep failed"):
        rp.reproduce(out, force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert stages == [["fig2.npz", "fig2.png", "fig3.npz", "fig3.png"]]  # written, then dropped
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # the staging folder is gone


def test_foreign_files_are_refused_before_the_work(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep me\n")
    assert main(["reproduce", "--out", str(tmp_path), "--force"]) == 2
    assert "holds files that reproduce does not write (mine.txt)" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]
