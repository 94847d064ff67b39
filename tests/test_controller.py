import numpy as np
import pytest

import hierlin as hl
from conftest import random_states
from tolerances import FEW_OPS, LAW_ROUNDOFF, roundoff


def test_xi0_matches_eqs_19_to_22(ctrl7):
    d = ctrl7.diagnostics(0.0, hl.paper_initial_state())
    # printed to one decimal in the paper
    np.testing.assert_allclose(d.xi[0], [-4, 0], atol=0.05)
    np.testing.assert_allclose(d.xi[1], [-3, 0, 2.4, 0, -1.9, 0], atol=0.05)
    np.testing.assert_allclose(d.xi[2], [0, -2.7, 0, 2.2, 0, -1.7], atol=0.05)
    np.testing.assert_allclose(d.xi[3], [0, 0], atol=0.05)
    # and the closed forms behind them: h2'' = -x_d'' = 3 w^2, h2'''' = -3 w^4, h3' = -3 w, ...
    w = 2 * np.pi / 7
    # tol: at rest (p = -e3, v = omega = 0) the state's terms are exact zeros; left: the jet r w^k cos, FEW_OPS
    np.testing.assert_allclose(d.xi[1][[0, 2, 4]], [-3, 3 * w**2, -3 * w**4], rtol=FEW_OPS)
    np.testing.assert_allclose(d.xi[2][[1, 3, 5]], [-3 * w, 3 * w**3, -3 * w**5], rtol=FEW_OPS)  # tol: as above


def test_hover_reference_at_rest(model):
    pos = (1.0, 2.0, -0.5)
    ctrl = hl.HierarchicalController(model, hl.Hover(position=pos))
    x = hl.hover_state(pos)
    d = ctrl.diagnostics(3.0, x)
    P = model.params
    # tol: u1 = g / beta1 with beta1 = p3 (p, R e3) / m = 1 / m, a few operations: FEW_OPS
    assert d.u[0] == pytest.approx(P.m_total * P.g, rel=FEW_OPS)
    # tol: at hover each torque term has an exact zero factor (p1 = p2 = 0, omega = Omega = 0, xi = 0): FEW_OPS
    np.testing.assert_allclose(d.u[1:], 0, atol=FEW_OPS)
    assert d.beta1 == pytest.approx(1 / P.m_total, rel=FEW_OPS)  # tol: one division, FEW_OPS
    assert d.det_beta2 > 0


def test_thrust_by_hand(ctrl7, model):
    """Eq. (9) written out from the physics (a_L + g e3 = tau p, eq. 2):
    u1 = (v1 + z_d'' - L_f0 v_Lz) / beta1 with L_f0 v_Lz = -m_B l |p'|^2 p3 / m - g and
    beta1 = p3 (p, R e3) / m; and with that thrust the load's vertical acceleration is
    exactly v1 + z_d''."""
    P = model.params
    rng = np.random.default_rng(5)
    F1 = ctrl7.gains[0]
    for t, x in zip(rng.uniform(0, 7, 40), random_states(rng, 40)):
        ref = ctrl7.reference.derivatives(t, 2)
        xi1 = np.array([x[9] - ref[0, 2], x[12] - ref[1, 2]])
        v1 = F1 @ xi1
        p, w = x[13:16], x[16:19]
        R = np.array(hl.quat_to_rot(*x[0:4]))
        pdot = np.cross(w, p)
        Lf0 = -P.m_B * P.l * (pdot @ pdot) * p[2] / P.m_total - P.g
        beta1 = p[2] * (p @ R[:, 2]) / P.m_total
        u1 = (v1 + ref[2, 2] - Lf0) / beta1
        u = ctrl7(t, x)
        # tol: u1 by the kernel and by ~40 ops here: roundoff(200, condition=10) = 3e-13 (1e-11 kept, looser)
        assert u[0] == pytest.approx(u1, rel=1e-11)
        a_Lz = model.dynamics(x, u)[12]
        # tol: u1's 3e-13 relative times a_L's scale g, + the dynamics' roundoff(100, scale=10): 4e-12 (kept, looser)
        assert a_Lz == pytest.approx(v1 + ref[2, 2], rel=1e-10, abs=1e-10)


def test_batched_equals_looped(ctrl7):
    rng = np.random.default_rng(6)
    X = random_states(rng, 64)
    t = rng.uniform(0, 10, 64)
    U = ctrl7(t, X)
    looped = np.array([ctrl7(ti, xi) for ti, xi in zip(t, X)])
    np.testing.assert_allclose(U, looped, rtol=LAW_ROUNDOFF, atol=LAW_ROUNDOFF)
    D = ctrl7.diagnostics(t, X)
    np.testing.assert_allclose(D.det_beta2, [ctrl7.diagnostics(ti, xi).det_beta2 for ti, xi in zip(t, X)],
                               rtol=LAW_ROUNDOFF)
    # a scalar t for a whole batch
    np.testing.assert_allclose(ctrl7(1.5, X), [ctrl7(1.5, xi) for xi in X], rtol=LAW_ROUNDOFF, atol=LAW_ROUNDOFF)


def test_inputs_not_modified(ctrl7):
    rng = np.random.default_rng(7)
    X = random_states(rng, 8)
    t = rng.uniform(0, 1, 8)
    X0, t0 = X.copy(), t.copy()
    ctrl7(t, X)
    ctrl7.diagnostics(t[0], X[0])
    assert np.array_equal(X, X0) and np.array_equal(t, t0)


def test_gains_are_copies(ctrl7):
    F = ctrl7.gains
    F[0][0] = 100.0
    assert ctrl7.gains[0][0] == pytest.approx(-1.0)


def test_yaw_error_is_wrapped(model):
    ctrl = hl.HierarchicalController(model, hl.Hover(yaw=np.pi - 0.1))
    x = hl.hover_state([0, 0, 0], yaw=-np.pi + 0.1)  # 0.2 rad away through +-pi
    # tol: atan2, a difference and a 2 pi wrap of values ~6: roundoff(10, scale=2 * pi) = 4e-14 <= FEW_OPS
    assert ctrl.diagnostics(0.0, x).xi[3][0] == pytest.approx(0.2, abs=FEW_OPS)


def test_singular_state_raises(ctrl7):
    x = hl.paper_initial_state()
    x[13:16] = [1.0, 0.0, 0.0]  # p3 = 0: load level with the drone, beta1 = 0
    with pytest.raises(hl.SingularStateError) as err:
        ctrl7(0.0, x)
    assert err.value.which == "beta1"
    X = np.tile(hl.paper_initial_state(), (3, 1))
    X[1] = x
    with pytest.raises(hl.SingularStateError, match="row 1"):
        ctrl7(0.0, X)


@pytest.mark.parametrize("t, x, match", [
    (0.0, np.zeros(19), "unit norm"),
    (0.0, np.ones((2, 3, 19)), "shape"),
    (np.nan, hl.paper_initial_state(), "t must be finite"),
    (np.zeros(3), hl.paper_initial_state(), "scalar"),
    (np.zeros(3), np.tile(hl.paper_initial_state(), (2, 1)), r"shape \(2,\)"),
    ("now", hl.paper_initial_state(), "t must be a real number"),
])
def test_bad_inputs_raise(ctrl7, t, x, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        ctrl7(t, x)


def test_reference_that_is_not_smooth_enough(model):
    class Rough(hl.Reference):
        max_order = 3

        def derivatives(self, t, order):
            return np.zeros(np.shape(t) + (order + 1, 4))

    with pytest.raises(hl.InvalidInputError, match="order 6 is needed"):
        hl.HierarchicalController(model, Rough())
    with pytest.raises(hl.InvalidInputError, match="Reference"):
        hl.HierarchicalController(model, lambda t: t)


def test_saddle_derivatives_closed_form():
    ref = hl.Saddle(period=6.0)
    t = np.array([0.3, 1.7])
    D = ref.derivatives(t, 6)
    w = 2 * np.pi / 6
    # tol: a few ops; cos at theta = wt + k pi/2 <= 11.2 with cos = -0.21: condition |theta tan| = 53
    tol = roundoff(10, condition=60)  # 4e-13
    np.testing.assert_allclose(D[:, 6, 0], -3 * w**6 * np.cos(w * t), rtol=tol)
    np.testing.assert_allclose(D[:, 5, 1], 3 * w**5 * np.cos(w * t), rtol=tol)
    np.testing.assert_allclose(D[:, 2, 2], -2 * (2 * w) ** 2 * np.cos(2 * w * t), rtol=tol)
    np.testing.assert_allclose(D[:, 0, 2], 2 * np.cos(2 * w * t) + 2, rtol=tol)
    assert np.all(D[..., 3] == 0)
    # finite differences of a lower derivative (central, h = 1e-5)
    h = 1e-5
    fd = (ref.derivatives(t + h, 5)[:, 5] - ref.derivatives(t - h, 5)[:, 5]) / (2 * h)
    # tol: h^2/6 max|z^(8)| = 1.7e-11 * 2 (2w)^8 = 1.2e-8, + eps |z^(5)| / h = 1.8e-9 (measured 1.5e-8)
    np.testing.assert_allclose(fd, D[:, 6], atol=1e-7)
