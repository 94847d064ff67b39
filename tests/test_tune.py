"""Gains from the closed form (issue #15 item 3): hl.tune scores each candidate on the closed
form and the winner is confirmed by simulation."""

from __future__ import annotations

import numpy as np
import pytest

import hierlin as hl
from hierlin.sim.conditions import ActuatorLimits

MODEL = hl.QuadLoad()
REF = hl.Saddle(7.0)
X0 = hl.paper_initial_state()
LIMITS = dict(limits=ActuatorLimits(f_max=8.0, M_max=(0.1, 0.1, 0.05)), max_tilt=45.0, min_tension=0.05)
SPEEDS = (0.5, 1.0, 3.0)


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_tune")


@pytest.fixture(scope="module")
def tuned():
    return hl.tune(MODEL, REF, X0, speeds=SPEEDS, n_samples=1001, **LIMITS)


def test_the_winner_is_the_best_feasible_candidate_and_flies_as_predicted(tuned):
    feasible = [c for c in tuned.candidates if c["feasible"]]
    assert len(tuned.candidates) == len(SPEEDS) ** 2 and 0 < len(feasible) < len(tuned.candidates)
    assert tuned.rms_error == min(c["rms_error"] for c in feasible)
    assert tuned.certificate.regular and tuned.certificate.flyable is True
    assert tuned.confirmed["statuses"] == ["completed"]
    # the closed form is what the simulation flies (DOP853 at rtol 1e-10): the scores are exact
    assert max(r["max_state_difference"] for r in tuned.confirmed["runs"]) < 1e-6
    ctrl = hl.HierarchicalController(MODEL, REF, tuned.gains)
    t = np.linspace(0.0, 21.0, 1001)
    res = hl.simulate(MODEL, ctrl, X0, 21.0, t_eval=t)
    e = np.linalg.norm(res.x[:, 7:10] - REF(t)[:, 0:3], axis=1)
    assert np.sqrt(np.mean(e * e)) == pytest.approx(tuned.rms_error, rel=1e-6)
    # better than the paper's gains (speeds 1, 1), which are feasible here
    paper = next(c for c in tuned.candidates if c["speeds"] == (1.0, 1.0))
    assert paper["feasible"] and tuned.rms_error < paper["rms_error"]
    assert "confirmed by simulation" in tuned.describe()


def test_every_rejection_is_a_limit_the_closed_form_leaves(tuned):
    for c in tuned.candidates:
        if c["feasible"]:
            continue
        h, v = c["speeds"]
        base = hl.HierarchicalController(MODEL, REF)
        poles = [np.linalg.eigvals(M) for M in base.closed_loop]
        gains = [hl.Poles(tuple(p * s)) for p, s in zip(poles, (v, h, h, v))]
        cert = hl.certify(REF, x0=X0, gains=gains, t_end=21.0, n_samples=1001, search=False, **LIMITS)
        assert cert.flyable is False, c


def test_no_feasible_gains_are_said_so():
    r = hl.tune(MODEL, REF, X0, speeds=(1.0,), limits=ActuatorLimits(f_max=1.0), confirm=False)
    assert r.gains is None and r.certificate is None and "no feasible gains" in r.describe()
    assert not r.candidates[0]["feasible"] and "f_max" in r.candidates[0]["rejected"]


@pytest.mark.parametrize("kw, match", [
    (dict(speeds=()), "speeds"), (dict(speeds=(1.0, -2.0)), "speeds"), (dict(speeds="fast"), "speeds"),
    (dict(n_samples=3), "n_samples"), (dict(max_tilt=-5.0), "max_tilt"), (dict(t_end=float("nan")), "t_end"),
])
def test_bad_options_are_refused_by_name(kw, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        hl.tune(MODEL, REF, X0, confirm=False, **kw)


def test_bad_states_and_models_are_refused():
    with pytest.raises(hl.InvalidInputError, match="x0s"):
        hl.tune(MODEL, REF, np.zeros((2, 18)), confirm=False)
    with pytest.raises(hl.InvalidInputError, match="QuadLoad"):
        hl.tune("quad", REF, X0, confirm=False)


def test_the_cli_tunes_and_writes_json(tmp_path, capsys):
    import json

    from hierlin.cli import main

    out = tmp_path / "tune.json"
    assert main(["tune", "saddle", "--x0", "paper", "--speeds", "1", "2", "--f-max", "8", "--no-confirm",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "gains: horizontal chains" in text and "| horizontal x |" in text
    doc = json.loads(out.read_text())
    assert len(doc["candidates"]) == 4 and len(doc["gains_poles"]) == 4 and doc["certificate"]["flyable"] is True
