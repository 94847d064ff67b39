"""hierlin.studies.factories: the one table from names to controllers and references, and the
command line, scenario files, the comparison and Monte Carlo building through it."""
import argparse

import numpy as np
import pytest

import hierlin as hl
from hierlin.errors import InvalidInputError
from hierlin.studies import compare, factories, montecarlo, scenario
from hierlin.studies.factories import (CONTROLLER_KINDS, REFERENCE_KINDS, controller_kind,
                                       make_controller, make_reference, reference_parameters)


@pytest.fixture(scope="module")
def saddle():
    return hl.Saddle(7.0)


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_every_controller_kind_builds_and_controls(kind, model, saddle):
    ctrl = make_controller(kind, model, saddle, rate=200.0)
    assert type(ctrl) is controller_kind(kind).cls
    assert ctrl.reference is saddle
    u = ctrl(0.0, hl.paper_initial_state())
    assert u.shape == (4,) and np.all(np.isfinite(u))
    assert u[0] > 0  # thrust up


def test_the_kinds_are_what_their_names_say(model, saddle):
    assert make_controller("hover-lqr-ff", model, saddle).feedforward is True
    assert make_controller("hover-lqr", model, saddle).feedforward is False
    sd = make_controller("sampled-data", model, saddle, rate=250, substeps=6)
    assert (sd.rate, sd.substeps) == (250.0, 6)
    assert type(sd.controller) is hl.HierarchicalController
    assert make_controller("geometric", model, saddle, k_x=3.0).k_x == 3.0


def test_unknown_controller_kind_names_the_value_and_the_choices(model, saddle):
    with pytest.raises(InvalidInputError) as err:
        make_controller("pid", model, saddle)
    msg = str(err.value)
    assert "'pid'" in msg and "kind" in msg
    assert all(repr(k) in msg for k in CONTROLLER_KINDS)


def test_missing_rate_is_refused_before_any_work(model, saddle, monkeypatch):
    monkeypatch.setattr(factories, "HierarchicalController", None)  # building anything would fail
    with pytest.raises(InvalidInputError) as err:
        make_controller("sampled-data", model, saddle)
    msg = str(err.value)
    assert "'sampled-data'" in msg and "rate" in msg and "None" in msg
    assert "'hierarchical'" in msg  # the kinds that need no rate
    for bad in (0.0, -5.0, float("nan"), float("inf"), True, "200"):
        with pytest.raises(InvalidInputError, match="rate must be a positive number"):
            make_controller("sampled-data", model, saddle, rate=bad)


def test_options_are_checked(model, saddle):
    with pytest.raises(InvalidInputError, match=r"'hover-lqr' takes the options \['Q', 'R', 'backend'\]; got also \['substeps'\]"):
        make_controller("hover-lqr", model, saddle, substeps=4)
    for kind in ("hierarchical", "geometric", "hover-lqr", "hover-lqr-ff"):
        assert "backend" in controller_kind(kind).options
    assert "substeps" in controller_kind("sampled-data").options


REFERENCE_EXAMPLES = {
    "saddle": {"period": 6.5}, "circle": {"center": [1.0, 0.0]}, "figure8": {"size": 1.0},
    "hover": {"position": [0.0, 0.0, 1.0]}, "step": {"end": [2.0, 0.0, 0.0]},
    "waypoints": {"points": [[0, 0, 0], [1, 0, 0], [1, 1, 0]], "total_time": 6.0},
}


@pytest.mark.parametrize("kind", REFERENCE_KINDS)
def test_every_reference_kind_builds(kind):
    ref = make_reference(kind, **REFERENCE_EXAMPLES[kind])
    assert isinstance(ref, hl.Reference)
    D = ref.derivatives(np.array([0.0, 0.5]), 2)
    assert D.shape == (2, 3, 4) and np.all(np.isfinite(D))
    assert set(REFERENCE_EXAMPLES[kind]) <= set(reference_parameters(kind))


def test_reference_errors_name_the_value_and_the_choices():
    with pytest.raises(InvalidInputError) as err:
        make_reference("spiral")
    assert "'spiral'" in str(err.value) and all(repr(k) in str(err.value) for k in REFERENCE_KINDS)
    with pytest.raises(InvalidInputError, match=r"'saddle' takes .*got also \['size'\]"):
        make_reference("saddle", size=2.0)
    with pytest.raises(InvalidInputError, match=r"'waypoints' needs \['points'\]"):
        make_reference("waypoints")
    with pytest.raises(InvalidInputError, match="period"):
        make_reference("circle", period=-1.0)


# ------------------------------------------------------------------ every path uses the table
def _scenario_file(tmp_path, ckind, rate=True, extra=""):
    path = tmp_path / f"{ckind}.toml"
    path.write_text(f'[reference]\nkind = "saddle"\n[controller]\nkind = "{ckind}"\n{extra}'
                    + ("[plant]\ncontrol_rate = 200.0\n" if rate else "") + "[run]\nt_end = 0.1\n")
    return path


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_scenario_builds_through_the_table(tmp_path, kind, model, saddle):
    _, ctrl, _, kw = scenario.load_scenario(_scenario_file(tmp_path, kind)).build()
    assert type(ctrl) is type(make_controller(kind, model, saddle, rate=200.0))
    assert kw["control_rate"] == 200.0


@pytest.mark.parametrize("kind", ["sampled-data", "robust", "supervised"])
def test_scenario_refuses_a_kind_built_for_a_rate_without_one(tmp_path, kind):
    assert [k for k in CONTROLLER_KINDS if controller_kind(k).needs_rate] == ["sampled-data", "robust", "supervised"]
    path = _scenario_file(tmp_path, kind, rate=False)
    with pytest.raises(scenario.ScenarioError,
                       match=f"{path}: missing plant.control_rate.*'{kind}' is built for a control rate"):
        scenario.load_scenario(path)


@pytest.mark.parametrize("kind", ["hover-lqr", "geometric"])
def test_scenario_runs_a_baseline_in_continuous_time(tmp_path, kind):
    """A hover-lqr file without a rate used to pass the parser and then crash in simulate: the
    continuous-time loop called evaluate_unchecked, which only the linearizing controllers have.
    The loops now take any controller through the Controller protocol (control_unchecked), so
    the file is accepted and runs."""
    res = scenario.run_scenario(_scenario_file(tmp_path, kind, rate=False), tmp_path / "out")
    assert res.status == hl.Status.COMPLETED
    assert "control_rate_hz" not in res.settings and res.settings["method"] == "DOP853"


def test_scenario_refuses_options_of_other_kinds_and_mujoco_without_rate(tmp_path):
    path = _scenario_file(tmp_path, "hover-lqr", extra='gains = "lqr"\n')
    with pytest.raises(scenario.ScenarioError, match="'hover-lqr' takes no gains"):
        scenario.load_scenario(path)
    path = tmp_path / "mj.toml"
    path.write_text('[reference]\nkind = "saddle"\n[plant]\nkind = "mujoco"\n[run]\nt_end = 0.1\n')
    with pytest.raises(scenario.ScenarioError, match="missing plant.control_rate.*mujoco"):
        scenario.load_scenario(path)


def _spy(monkeypatch, module):
    calls = []
    real = factories.make_controller

    def spy(kind, *args, **kwargs):
        calls.append(kind)
        return real(kind, *args, **kwargs)

    assert module.make_controller is real  # the module builds with the table's function
    monkeypatch.setattr(module, "make_controller", spy)
    return calls


def test_montecarlo_builds_through_the_table(monkeypatch):
    assert montecarlo.CONTROLLERS == CONTROLLER_KINDS
    calls = _spy(monkeypatch, montecarlo)
    spec = montecarlo.MonteCarloSpec(controller="geometric", t_end=0.05, rate=100.0, settle=0.0)
    row = montecarlo.run_sample(spec.__dict__, 0, 3)
    assert calls == ["geometric"] and row["status"] == "completed"
    with pytest.raises(InvalidInputError) as err:
        montecarlo.MonteCarloSpec(controller="pid")
    assert "'pid'" in str(err.value) and all(repr(k) in str(err.value) for k in CONTROLLER_KINDS)


def test_compare_builds_through_the_table(monkeypatch):
    assert set(compare.LABELS) == set(CONTROLLER_KINDS)
    calls = _spy(monkeypatch, compare)
    kind, what, value, ok, status = compare._robust_run(("hover-lqr-ff", "rate_hz", 100, 0.05, 0.0))
    assert calls == ["hover-lqr-ff"] and status == "completed"


def test_cli_builds_through_the_table(monkeypatch, capsys):
    from hierlin import cli

    assert cli.make_reference is factories.make_reference
    calls = []
    monkeypatch.setattr(cli, "make_reference", lambda kind, **p: calls.append((kind, p)) or make_reference(kind, **p))
    ns = argparse.Namespace(reference="figure-eight", period=None, radius=1.5, total_time=None)
    assert isinstance(cli._certify_reference(ns), type(make_reference("figure8")))
    assert calls == [("figure8", {"size": 1.5})]
    with pytest.raises(SystemExit):
        cli.main(["montecarlo", "--controller", "pid", "--out", "unused"])
    err = capsys.readouterr().err
    assert "'pid'" in err and all(repr(k) in err for k in CONTROLLER_KINDS)
