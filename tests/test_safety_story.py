"""One safety story (issue #16 item 1): every command starts from the same default state
(eq. 18), answers in the same words (regular along the reference / regular from this start /
flyable within limits), and so ``hierlin certify`` and ``hierlin simulate`` agree."""

import re

import numpy as np
import pytest

import hierlin as hl
from hierlin.studies.factories import DEFAULT_START, describe_start, initial_state
from conftest import run_cli


def _run(*argv):
    return run_cli(*argv)


@pytest.mark.parametrize("period, regular", [(6.0, False), (7.0, True)])
def test_certify_and_simulate_agree(period, regular):
    cert = _run("certify", "saddle", "--period", f"{period:g}", "--no-search")
    sim = _run("simulate", "--period", f"{period:g}")
    assert cert.returncode == sim.returncode == (0 if regular else 1), (cert.stdout, cert.stderr, sim.stderr)
    # both say what they checked, in the same words
    assert "regular along the reference:  yes" in cert.stdout
    assert f"regular from this start:      {'yes' if regular else 'NO'} (start eq. 18" in cert.stdout
    assert "flyable within limits:        not checked" in cert.stdout
    assert "regular along the reference  yes" in sim.stdout
    assert f"regular from this start (eq. 18)  {'yes' if regular else 'NO'}" in sim.stdout
    if not regular:
        t_cert = float(re.search(r"NO \(start eq\. 18, over \[0, 18\] s\): at t = ([\d.]+) s: R\(3,3\) = 0",
                                 cert.stdout).group(1))
        t_sim = float(re.search(r"stopped at t = ([\d.]+) s", sim.stdout).group(1))
        assert "R(3,3)" in sim.stdout
        # the certificate samples 4001 points over 18 s; the simulation stops at a margin of 1e-6
        assert abs(t_cert - t_sim) < 0.01 and 2.6 < t_sim < 2.7


def test_the_default_start_is_eq18_everywhere(tmp_path):
    x18 = hl.paper_initial_state()
    assert DEFAULT_START == "paper"
    np.testing.assert_array_equal(initial_state(DEFAULT_START, hl.Saddle(6.0)), x18)
    # a scenario file without [initial] flies from it
    f = tmp_path / "s.toml"
    f.write_text('[reference]\nkind = "saddle"\nperiod = 6.0\n[run]\nt_end = 1.0\n')
    from hierlin.studies.scenario import load_scenario

    _, _, x0, _ = load_scenario(f).build()
    np.testing.assert_array_equal(x0, x18)
    # the certificate's default (CLI) start is it, and it says so
    cert = hl.certify(hl.Saddle(6.0), x0=x18, search=False)
    assert cert.settings["start"] == "eq. 18" and cert.regular_along_reference and cert.regular_from_start is False
    assert cert.first_failure[0:1] == ("transient",) and cert.first_failure[2] == "R33"
    assert cert.verdict() == "REGULAR along the reference, SINGULAR from this start (eq. 18)"


def test_certificate_words_for_each_question():
    ref = hl.Saddle(7.0)
    plain = hl.certify(ref, search=False)
    assert plain.regular_from_start is None and "regular from this start:      not checked" in plain.describe()
    on = hl.certify(ref, x0=initial_state("reference", ref), search=False)
    assert on.settings["start"] == "on the reference" and on.regular_from_start
    off = initial_state("reference", ref, offset=(0.2, 0.0, 0.0))
    assert describe_start(off, ref) == "on the reference + offset [0.2, 0.0, 0.0] m"
    lim = hl.certify(ref, x0=hl.paper_initial_state(), search=False, max_tilt=10.0)
    assert lim.flyable is False and "flyable within limits:        NO" in lim.describe()
    assert lim.verdict().endswith("NOT FLYABLE within the limits")


def test_the_two_critical_periods():
    """The numbers the docs state: along the reference 5.947 s, from eq. (18) 6.203 s (R(3,3))."""
    cert = hl.certify(hl.Saddle(7.0), x0=hl.paper_initial_state(), tol=1e-3)
    assert cert.fastest["value"] == pytest.approx(5.947, abs=2e-3) and cert.fastest["condition"] == "R33"
    assert cert.fastest_from_start["value"] == pytest.approx(6.203, abs=2e-3)
    assert cert.fastest_from_start["condition"] == "R33"
    m = hl.QuadLoad()
    for T, ok in ((6.19, False), (6.21, True)):
        res = hl.simulate(m, hl.HierarchicalController(m, hl.Saddle(T)), hl.paper_initial_state(), 3 * T)
        assert res.ok is ok, (T, res.message)
    assert "5.947" in hl.Saddle.__doc__ and "6.203" in hl.Saddle.__doc__
