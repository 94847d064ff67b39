"""Monte Carlo of another reference than the saddle: MonteCarloSpec(reference=...) and
hierlin montecarlo FILE.toml (its reference, controller kind, rate and duration)."""


import numpy as np
import pandas as pd
import pytest

import hierlin as hl
from hierlin.errors import InvalidInputError
from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo, spec_reference
from conftest import run_cli

CIRCLE = {"kind": "circle", "radius": 1.0, "period": 8.0}


def test_spec_with_a_reference_flies_it_and_measures_against_it():
    spec = MonteCarloSpec(controller="geometric", t_end=8.0, rate=100.0, settle=4.0, reference=CIRCLE)
    ref = spec_reference(spec)
    assert isinstance(ref, hl.Circle) and ref.radius == 1.0
    rows = monte_carlo(spec, 3, seed=2, executor="serial")
    assert [r["status"] for r in rows] == ["completed"] * 3
    # against the saddle, the same flights would be metres off: the error is the circle's
    assert max(r["max_error_m"] for r in rows) < 0.2
    saddle = monte_carlo(MonteCarloSpec(controller="geometric", t_end=8.0, rate=100.0, settle=4.0), 3, seed=2,
                         executor="serial")
    assert [r["d_position"] for r in rows] == [r["d_position"] for r in saddle]  # the same draws


@pytest.mark.parametrize("bad, match", [({"radius": 1.0}, "reference must be a dict"),
                                        ({"kind": "spiral"}, "spiral"),
                                        ({"kind": "circle", "radius": -1.0}, "radius")])
def test_spec_refuses_a_bad_reference(bad, match):
    with pytest.raises(InvalidInputError, match=match):
        MonteCarloSpec(reference=bad)


def _cli(*argv):
    return run_cli(*argv)


def test_cli_takes_a_scenario_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[reference]\nkind = "circle"\nradius = 1.0\nperiod = 8.0\n[controller]\nkind = "geometric"\n'
                 '[plant]\ncontrol_rate = 100.0\n[run]\nt_end = 8.0\n')
    proc = _cli("montecarlo", f, "--n", 3, "--out", tmp_path / "o", "-q")
    assert proc.returncode == 0, proc.stderr
    table = pd.read_csv(tmp_path / "o" / "montecarlo.csv")
    assert list(table["status"]) == ["completed"] * 3 and table["max_error_m"].max() < 0.2
    proc = _cli("montecarlo", f, "--n", 3, "--rate", 50, "--out", tmp_path / "o2")
    assert proc.returncode == 2 and "--rate does not apply with a scenario file" in proc.stderr
    g = tmp_path / "g.toml"
    g.write_text(f.read_text() + '[limits]\nf_max = 6.0\n')
    proc = _cli("montecarlo", g, "--n", 3, "--out", tmp_path / "o3")
    assert proc.returncode == 2 and "also sets [limits]" in proc.stderr
    h = tmp_path / "h.toml"
    h.write_text('[reference]\nkind = "saddle"\n[run]\nt_end = 7.0\n')
    proc = _cli("montecarlo", h, "--n", 3, "--out", tmp_path / "o4")
    assert proc.returncode == 2 and "needs [plant] control_rate" in proc.stderr


def test_cli_takes_the_controllers_options_and_turbulence(tmp_path):
    """[controller]'s options reach every sample (the robust law with its estimate), and
    --turbulence draws a Dryden seed per sample (the CSV's turbulence_seed column)."""
    import pandas as pd
    f = tmp_path / "mc.toml"
    f.write_text('[reference]\nkind = "saddle"\nperiod = 7.0\n[controller]\nkind = "robust"\nobserver_bandwidth = 20.0\n'
                 '[plant]\ncontrol_rate = 100\n[run]\nt_end = 1.0\n')
    r = _cli("montecarlo", f, "--n", "2", "--executor", "serial", "--turbulence", "light", "--out", tmp_path / "o", "-q")
    assert r.returncode == 0, r.stderr
    d = pd.read_csv(tmp_path / "o" / "montecarlo.csv")
    assert list(d["status"]) == ["completed"] * 2 and d["turbulence_seed"].nunique() == 2
    r = _cli("montecarlo", f, "--n", "2", "--turbulence", "gale", "--out", tmp_path / "p")
    assert r.returncode != 0 and "gale" in r.stderr
