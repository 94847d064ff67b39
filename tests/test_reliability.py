"""Runs end with a status, never NaN; inputs are never modified; files are reproducible."""
import json

import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload import singularity as S
from hierlin.quadload.analytic import analytic_solution, output_jets
from hierlin.quadload.flatness import flat_to_state
from hierlin.sim.api import linear_response


def ro(a):
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def test_T5_saddle_from_eq18_ends_at_R33_as_predicted(model):
    ctrl = hl.HierarchicalController(model, hl.Saddle(5.0))
    rep = S.check_transient(ctrl, hl.paper_initial_state(), np.linspace(0, 5, 5001))
    assert not rep.regular and rep.condition == "R33"
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=15.0)
    assert res.status is hl.Status.SINGULAR_DECOUPLING and "R(3,3)" in res.message
    assert res.t_final == pytest.approx(rep.first_failure[0], abs=2e-3)
    for arr in (res.x, res.u, res.h, res.deviation, res.dets, res.tension, res.x_final):
        assert np.all(np.isfinite(arr))


def test_T5_saddle_on_the_reference_is_refused_at_once(model):
    """Started on the T = 5 reference, N1 = g + z_d''(0) < 0: the cable cannot be taut."""
    ref = hl.Saddle(5.0)
    rep = S.check_reference(ref)
    assert rep.first_failure == (0.0, "N1")
    D = ref.derivatives(np.array([0.0]), 6)
    x0 = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3]).x[0]
    res = hl.simulate(model, hl.HierarchicalController(model, ref), x0, t_end=5.0)
    # the load starts above the drone (p3 > 0): beta1 < 0 and N1 < 0, the singular side
    assert res.status is hl.Status.SINGULAR_BETA1 and res.t_final == 0.0
    assert "N1" in res.message and "beta1" in res.message


class Drop(hl.Reference):
    """z_d = -c t^4 (smooth, every order analytic): z_d'' = -12 c t^2 passes -g at
    t* = sqrt(g / (12 c)); the load starts at rest on the reference, so xi = 0 and the closed
    loop follows z_d exactly: N1 = g - 12 c t^2 and the tension m_L N1 / |p3| reach 0 at t*."""

    def __init__(self, c=1.0):
        self.c = c

    def derivatives(self, t, order):
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape + (order + 1, 4))
        coeffs = [1, 4, 12, 24, 24]
        for k in range(min(order, 4) + 1):
            out[..., k, 2] = -self.c * coeffs[k] * t ** (4 - k)
        return out


def test_slack_cable_scenario(model):
    ctrl = hl.HierarchicalController(model, Drop())
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=3.0)
    t_star = np.sqrt(model.params.g / 12.0)
    assert res.status is hl.Status.SLACK_CABLE
    assert res.t_final == pytest.approx(t_star, abs=1e-6)
    assert np.all(res.tension >= 0) and res.tension.min() < 0.05
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u))


def test_norm_drift_status(model, ctrl7):
    # tol: not a bound: norm_tol, a setting below what rtol = atol = 1e-3 lets |q| and |p| drift, so that the run ends with NORM_DRIFT
    res = hl.fly(model, ctrl7, hl.paper_initial_state(), t_end=21.0, rtol=1e-3, atol=1e-3,
                      norm_tol=1e-9)
    assert res.status is hl.Status.NORM_DRIFT and "drifted" in res.message


def test_no_public_function_writes_to_its_inputs(model, ctrl7, tmp_path):
    x = ro(hl.paper_initial_state())
    X = ro(np.tile(hl.paper_initial_state(), (3, 1)))
    u = ro([3.0, 0, 0, 0])
    U = ro(np.tile([3.0, 0, 0, 0], (3, 1)))
    t = ro([0.0, 0.5, 1.0])
    py = hl.HierarchicalController(model, hl.Saddle(7.0), backend="python")
    calls = [
        lambda: model.dynamics(x, u), lambda: model.dynamics(X, U), lambda: model.tension(X, U),
        lambda: model.fields(X), lambda: hl.validate_state(X), lambda: hl.quadload.state.normalize_state(X),
        lambda: hl.rot_to_quat(ro(np.eye(3))), lambda: hl.yaw_of_quat(ro(x[0:4])),
        lambda: hl.StateView(X).p, lambda: hl.hover_state(ro([1, 2, 3])),
        lambda: ctrl7(0.0, x), lambda: ctrl7(t, X), lambda: ctrl7.diagnostics(t, X),
        lambda: ctrl7.control_unchecked(0.0, x), lambda: ctrl7.evaluate_unchecked(t, X),
        lambda: ctrl7(0.0, x, normalize=True), lambda: py(0.0, x), lambda: py(t, X),
        lambda: hl.simulate(model, ctrl7, x, t_end=0.5, t_eval=ro([0.0, 0.25, 0.5])),
        lambda: hl.simulate(model, ctrl7, x, t_end=0.5, integrator="compiled"),
        lambda: analytic_solution(ctrl7, x, t), lambda: S.check_transient(ctrl7, x, t),
        lambda: flat_to_state(ro(np.zeros((7, 3))), ro(np.zeros(3))),
        lambda: S.check_trajectory(t, ro(np.zeros((3, 7, 3))), ro(np.zeros((3, 3)))),
        lambda: S.physical_conditions(X, ro([9.81] * 3)),
        lambda: hl.lqr_gain(2, Q=ro(np.eye(2))), lambda: hl.pole_gain(ro([-1.0, -2.0])),
        lambda: hl.HierarchicalController(model, hl.Saddle(), gains=[ro([-1, -2]), None, None, None]),
        lambda: linear_response(ro(ctrl7.closed_loop[0]), ro([1.0, 0.0]), t),
        lambda: output_jets(ro(ctrl7.closed_loop[0]), ro([[1.0, 0.0]]), 4),
        lambda: hl.Saddle().derivatives(t, 6), lambda: hl.Hover(position=ro([0, 0, 1])),
    ]
    copies = [a.copy() for a in (x, X, u, U, t)]
    for call in calls:
        call()  # a write into a read-only input raises ValueError
    for a, c in zip((x, X, u, U, t), copies):
        assert np.array_equal(a, c)


def test_same_inputs_give_byte_identical_files(tmp_path):
    from hierlin.cli import main

    for d in ("a", "b"):
        assert main(["simulate", "--t-end", "3", "--out", str(tmp_path / d)]) == 0
    a, b = ((tmp_path / d / "simulate.json").read_bytes() for d in ("a", "b"))
    assert a == b
    meta = json.loads(a)["settings"]
    assert {"rtol", "atol", "method", "params", "gains", "hierlin_version", "singular_margin"} <= set(meta)


def test_files_are_not_overwritten_without_force(tmp_path, capsys):
    from hierlin.cli import main

    assert main(["simulate", "--t-end", "1", "--out", str(tmp_path)]) == 0
    before = (tmp_path / "simulate.json").read_bytes()
    assert main(["simulate", "--t-end", "2", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "simulate.json").read_bytes() == before
    assert main(["simulate", "--t-end", "2", "--out", str(tmp_path), "--force"]) == 0
    assert json.loads((tmp_path / "simulate.json").read_text())["t_end"] == 2.0
    assert not list(tmp_path.glob("*.tmp"))
