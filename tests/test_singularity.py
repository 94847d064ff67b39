import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload import singularity as S
from conftest import random_states
from tolerances import LAW_ROUNDOFF, law_roundoff, roundoff


def test_beta1_closed_form_numerically(ctrl7, model):
    rng = np.random.default_rng(11)
    X = random_states(rng, 100)
    d = ctrl7.diagnostics(rng.uniform(0, 7, 100), X)
    c = S.physical_conditions(X, np.zeros(100))
    # the law's beta1 (its kernel's jets) against the same product in NumPy: the law's rounding
    np.testing.assert_allclose(d.beta1, c["p3"] * c["pRe3"] / model.params.m_total, rtol=0, atol=law_roundoff(d.beta1))


def test_appendix_identity_N2(ctrl7, model):
    """N2 = (m_L + m_B) N1 + l m_B (omega, omega) p3 equals f p3 (p, R e3) with the controller's
    thrust f, so N2 = 0 exactly when (p, R e3) = 0 (given f, p3 != 0). The paper's last line
    f((p x (p x f R e3))(3) + R(3,3)) has a spurious f: p x (p x R e3) + R e3 = p (p, R e3)."""
    P = model.params
    rng = np.random.default_rng(12)
    X = random_states(rng, 200)
    t = rng.uniform(0, 7, 200)
    d = ctrl7.diagnostics(t, X)
    zdd = ctrl7.reference.derivatives(t, 2)[:, 2, 2]
    N1 = d.v[:, 0] + P.g + zdd
    w2 = np.sum(X[:, 16:19] ** 2, axis=1)
    N2 = P.m_total * N1 + P.l * P.m_B * w2 * X[:, 15]
    c = S.physical_conditions(X, N1)
    # each row: the law's f and v1 rounded (LAW_ROUNDOFF of their own size), f carried by |p3 (p, R e3)| <= 1,
    # N1 by m; NumPy's few products here round at FEW_OPS, 1e-3 of that
    f_tol = LAW_ROUNDOFF * np.maximum(1.0, np.abs(d.u[:, 0]))
    N1_tol = LAW_ROUNDOFF * np.maximum(1.0, np.abs(N1))
    assert np.all(np.abs(N2 - d.u[:, 0] * c["p3"] * c["pRe3"]) <= f_tol + P.m_total * N1_tol)
    # and N1 is the load's vertical acceleration plus g on the closed loop: f's rounding carried into a_Lz by
    # |p3 (p, R e3)| / m <= 1 / m, N1's own, and the model's evaluation (test_model: roundoff(450, condition=21))
    a_Lz = model.dynamics(X, d.u)[:, 12]
    model_tol = roundoff(450, condition=21) * np.maximum(1.0, np.abs(a_Lz))
    assert np.all(np.abs(N1 - (a_Lz + P.g)) <= f_tol / P.m_total + N1_tol + model_tol)


def _base_state():
    x = hl.hover_state([0, 0, 1.0])
    p = np.array([0.3, -0.2, -1.0])
    x[13:16] = p / np.linalg.norm(p)
    w = np.array([0.5, 0.8, 0.0])
    x[16:19] = w - (w @ x[13:16]) * x[13:16]
    x[10:13] = [0.2, -0.1, 0.0]
    x[4:7] = [0.1, 0.2, 0.3]
    return x


def _ratios(values, factors, power):
    r = np.array(values) / np.array(factors) ** power
    return r


def test_det_beta2_has_N1_squared(model):
    """det beta2 / N1^2 tends to a nonzero constant as N1 -> 0 (N1 set through a hover
    reference: v1 = -(x_Lz - z_d) when v_Lz = 0)."""
    x = _base_state()
    g = model.params.g
    dets, N1s = [], []
    for eps in (1e-2, 1e-3, 1e-4):
        ctrl = hl.HierarchicalController(model, hl.Hover(position=(0, 0, x[9] - g + eps)))
        d = ctrl.diagnostics(0.0, x)
        dets.append(d.det_beta2)
        N1s.append(d.v[0] + g)
    r = _ratios(dets, N1s, 2)
    assert abs(r[2] / r[1] - 1) < 5e-3 and abs(r[1] / r[0] - 1) < 5e-2 and abs(r[2]) > 1e6


def test_det_beta2_has_N2_squared(model):
    x = _base_state()
    P = model.params
    ctrl = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0.5)))
    N1 = ctrl.diagnostics(0.0, x).v[0] + P.g
    p = x[13:16]
    wh = x[16:19] / np.linalg.norm(x[16:19])
    s_star = np.sqrt(-P.m_total * N1 / (P.l * P.m_B * p[2]))  # |omega| where N2 = 0
    dets, N2s = [], []
    for ds in (1e-2, 1e-3, 1e-4):
        xx = x.copy()
        xx[16:19] = (s_star + ds) * wh
        dets.append(ctrl.diagnostics(0.0, xx).det_beta2)
        N2s.append(P.m_total * N1 + P.l * P.m_B * (s_star + ds) ** 2 * p[2])
    r = _ratios(dets, N2s, 2)
    assert abs(r[2] / r[0] - 1) < 1e-3 and abs(r[0]) > 1e6


def test_det_beta2_has_R33(model):
    """Roll towards 90 deg (the Z-Y-X yaw stays regular there): det beta2 / R(3,3) -> const."""
    ctrl = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0.5)))
    dets, R33 = [], []
    for dphi in (1e-2, 1e-3, 1e-4):
        phi = np.pi / 2 - dphi
        x = _base_state()
        x[0:4] = [np.cos(phi / 2), np.sin(phi / 2), 0, 0]
        x[13:16] = [0, -np.sin(0.5), -np.cos(0.5)]
        w = np.array([0.3, 0.1, 0.2])
        x[16:19] = w - (w @ x[13:16]) * x[13:16]
        dets.append(ctrl.diagnostics(0.0, x).det_beta2)
        R33.append(np.cos(phi))
    r = _ratios(dets, R33, 1)
    assert abs(r[2] / r[1] - 1) < 1e-2 and abs(r[2]) > 1e6


def test_paper_sweep_statements():
    """T = 5 singular, T >= 6 regular; the free-fall bound T* = sqrt(32 pi^2 / g)."""
    # tol: 16 pi^2 a (a = 2) and 32 pi^2 differ by powers of two (exact), then the same / g and sqrt: equal bits
    assert S.free_fall_period() == pytest.approx(np.sqrt(32 * np.pi**2 / 9.81), rel=1e-14)
    assert S.free_fall_period() == pytest.approx(5.674, abs=5e-4)
    sweep = {r["T"]: r for r in S.period_sweep([5.0, 5.5, 6.0, 6.5, 7.0])}
    assert not sweep[5.0]["regular"] and sweep[5.0]["condition"] == "N1"
    assert all(sweep[T]["regular"] for T in (6.0, 6.5, 7.0))


def test_critical_period_is_set_by_R33():
    """Measured: the reference becomes singular at T_c ~ 5.947 s > T* through R(3,3) = 0 (the
    thrust tilts past horizontal while the cable whips), before free fall is reached."""
    T_c, cond = S.critical_period(lo=5.0, hi=7.0, tol=1e-3)
    assert cond == "R33"
    assert S.free_fall_period() < T_c < 6.0
    assert S.check_reference(hl.Saddle(T_c)).regular
    assert not S.check_reference(hl.Saddle(T_c - 1e-3)).regular


def test_reference_analysis_agrees_with_a_simulation_started_on_it(model):
    """T = 5.9 is predicted singular (R33) at t ~ 0.31 s: the closed loop started on the
    reference stops there; T = 6 is predicted regular and completes."""
    from hierlin.quadload.flatness import flat_to_state

    for T, ok in ((5.9, False), (6.0, True)):
        ref = hl.Saddle(T)
        rep = S.check_reference(ref)
        D = ref.derivatives(np.array([0.0]), 6)
        x0 = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3]).x[0]
        res = hl.simulate(model, hl.HierarchicalController(model, ref), x0, t_end=T)
        assert res.ok == ok == rep.regular
        if not ok:
            assert rep.condition == "R33" and "R(3,3)" in res.message
            assert res.t_final == pytest.approx(rep.first_failure[0], abs=5e-3)


def test_transient_check_matches_simulation_stop(model):
    ctrl = hl.HierarchicalController(model, hl.Saddle(6.0))
    rep = S.check_transient(ctrl, hl.paper_initial_state(), np.linspace(0, 6, 6001))
    assert not rep.regular and rep.condition == "R33"
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=6.0)
    assert res.t_final == pytest.approx(rep.first_failure[0], abs=2e-3)
