import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from fuzzing import examples

import hierlin as hl
from conftest import random_states
from tolerances import roundoff


def hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def newton_euler(x, u, P):
    """Independent derivation: Newton's law for the drone and the load separately, with the
    tension T an unknown and the constraints x_B = x_L - l p, |p| = 1, (p, omega) = 0.

    Unknowns a_L (3), omegadot (3), T: m_L a_L = -T p - m_L g e3,
    m_B (a_L - l pddot) = f R e3 + T p - m_B g e3 with pddot = omegadot x p + omega x (omega x p),
    (p, omegadot) = 0.  Solved as a 7x7 linear system."""
    q, W, v, p, w = x[0:4], x[4:7], x[10:13], x[13:16], x[16:19]
    R = np.array(hl.quat_to_rot(*q))
    f, M = u[0], u[1:]
    e3 = np.array([0, 0, 1.0])
    A = np.zeros((7, 7))
    rhs = np.zeros(7)
    A[0:3, 0:3] = P.m_L * np.eye(3)
    A[0:3, 6] = p
    rhs[0:3] = -P.m_L * P.g * e3
    # m_B a_L - m_B l (omegadot x p) - T p = f R e3 - m_B g e3 + m_B l omega x (omega x p)
    A[3:6, 0:3] = P.m_B * np.eye(3)
    A[3:6, 3:6] = P.m_B * P.l * hat(p)  # -(wd x p) = p x wd
    A[3:6, 6] = -p
    rhs[3:6] = f * R @ e3 - P.m_B * P.g * e3 + P.m_B * P.l * np.cross(w, np.cross(w, p))
    A[6, 3:6] = p
    sol = np.linalg.solve(A, rhs)
    a_L, wdot, T = sol[0:3], sol[3:6], sol[6]
    J = P.J
    Wdot = np.linalg.solve(J, M - np.cross(W, J @ W))
    # quaternion kinematics q' = 1/2 q (x) (0, W), Hamilton product written out
    q0, qv = q[0], q[1:]
    qdot = 0.5 * np.concatenate([[-qv @ W], q0 * W + np.cross(qv, W)])
    return np.concatenate([qdot, Wdot, v, a_L, np.cross(w, p), wdot]), T


def test_dynamics_agree_with_newton_euler(model):
    rng = np.random.default_rng(1)
    X = random_states(rng, 50)
    U = np.column_stack([rng.uniform(1, 5, 50), 0.01 * rng.normal(size=(50, 3))])
    # tol: a 7x7 solve (cond 21) and ~60 ops against the model's ~150: roundoff(450, condition=21) = 1e-12
    tol = roundoff(450, condition=21)
    for x, u in zip(X, U):
        xdot_ref, T_ref = newton_euler(x, u, model.params)
        np.testing.assert_allclose(model.dynamics(x, u), xdot_ref, rtol=tol, atol=tol)
        assert abs(model.tension(x, u) - T_ref) < tol * max(1.0, abs(T_ref))


def test_rotation_kinematics_rdot_equals_r_hat_omega(model):
    # dR/dt along q' (central difference, step 1e-6) equals R hat(Omega) (eq. 5).
    rng = np.random.default_rng(2)
    for x in random_states(rng, 20):
        q = x[0:4]
        qdot = model.dynamics(x, [2.0, 0, 0, 0])[0:4]
        eps = 1e-6
        Rp = np.array(hl.quat_to_rot(*(q + eps * qdot)))
        Rm = np.array(hl.quat_to_rot(*(q - eps * qdot)))
        R = np.array(hl.quat_to_rot(*q))
        # tol: R's ~10 ops rounded over the step: roundoff(10) / 1e-6 = 7e-9; truncation step^2 |R'''| / 6 ~ 1e-13
        np.testing.assert_allclose((Rp - Rm) / (2 * eps), R @ hat(x[4:7]), atol=1e-8)


def test_hover_is_an_equilibrium(model):
    x = hl.hover_state([1.0, -2.0, 3.0], yaw=0.7)
    u = [model.params.m_total * model.params.g, 0, 0, 0]
    # tol: all else exact zeros (q1 = q2 = 0: R e3 = e3 exactly); (1/m)(m g) - g, 3 roundings: 3 eps g = 6.5e-15
    assert np.abs(model.dynamics(x, u)).max() < 1e-14
    # tol: m_L (m g) / m, 3 roundings: 3 eps = 6.7e-16 relative
    assert model.tension(x, u) == pytest.approx(model.params.m_L * model.params.g, rel=1e-14)


def test_batched_equals_looped(model):
    rng = np.random.default_rng(3)
    X = random_states(rng, 30)
    U = rng.normal(size=(30, 4)) + [3, 0, 0, 0]
    batched = model.dynamics(X, U)
    looped = np.array([model.dynamics(x, u) for x, u in zip(X, U)])
    # tol: the same +, *, / in the same order on floats and on arrays, each correctly rounded: equal bits
    np.testing.assert_allclose(batched, looped, rtol=1e-14, atol=1e-14)


@settings(max_examples=examples(200), deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), f=st.floats(0, 20), M=st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_constraints_preserved_to_first_order(seed, f, M):
    model = hl.QuadLoad()
    x = random_states(np.random.default_rng(seed), 1, spread=1.0)[0]
    xd = model.dynamics(x, [f, *M])
    scale = 1 + np.abs(xd).max()
    # tol: ~20 ops of terms up to |omega|^2 and |xd|: roundoff(20, condition=10) = 1e-13 of the scale
    tol = roundoff(20, condition=10) * scale
    assert abs(x[0:4] @ xd[0:4]) < tol            # q . q' = 0
    assert abs(x[13:16] @ xd[13:16]) < tol        # p . p' = 0
    # d/dt (p, omega) = p' . omega + p . omega' = 0
    assert abs(xd[13:16] @ x[16:19] + x[13:16] @ xd[16:19]) < tol


def test_inputs_are_not_modified(model):
    rng = np.random.default_rng(4)
    X = random_states(rng, 5)
    U = rng.normal(size=(5, 4))
    X0, U0 = X.copy(), U.copy()
    model.dynamics(X, U)
    model.tension(X, U)
    assert np.array_equal(X, X0) and np.array_equal(U, U0)


@pytest.mark.parametrize("kwargs, match", [
    ({"m_B": 0.0}, r"m_B must be positive and finite; got m_B = 0.0"),
    ({"m_L": -1.0}, r"m_L must be positive and finite; got m_L = -1.0"),
    ({"l": float("nan")}, r"l must be positive and finite; got l = nan"),
    ({"g": "9.81"}, r"g must be a real number; got '9.81'"),
    ({"J_B": (1e-3, 1e-3, -1e-3)}, r"J_B must be positive definite; its eigenvalues are"),
    ({"J_B": ((1, 2, 0), (0, 1, 0), (0, 0, 1))}, r"J_B must be symmetric"),
    ({"J_B": (1, 2)}, r"J_B must be a finite 3x3 matrix or 3 diagonal entries in kg m\^2"),
])
def test_bad_parameters(kwargs, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        hl.QuadLoadParams(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    ({"m_L": 100.0}, r"m_L / m_B \(load 100 kg on a 0.2 kg drone\) = 500 is outside the plausible range \[0.001, 5\]"),
    ({"m_L": 1e-5}, r"m_L / m_B .* = 5e-05 is outside"),
    ({"m_B": 2000.0, "m_L": 1000.0, "J_B": (500.0, 500.0, 900.0)}, r"m_B \(kg\) = 2000 is outside the plausible range \[0.001, 1000\]"),
    ({"l": 1000.0}, r"l \(m\) = 1000 is outside the plausible range \[0.01, 100\]"),
    ({"l": 1e-3}, r"l \(m\) = 0.001 is outside"),
    ({"g": 98.1}, r"g \(m/s\^2\) = 98.1 is outside the plausible range \[1, 30\]"),
    ({"J_B": (2.0, 2.0, 4.0)}, r"radii of gyration sqrt\(lambda\(J_B\) / m_B\) = \[3.162, 3.162, 4.472\] m .* outside the plausible range \[0.001, 3\] m"),   # g m^2 for kg m^2
    ({"J_B": (1e-4, 1e-4, 1e-2)}, r"violate the triangle inequality J1 \+ J2 >= J3"),
])
def test_implausible_parameters_warn_but_are_accepted(kwargs, match):
    """Outside the documented envelope (hierlin.quadload.params.PLAUSIBLE): a warning of the
    package's own class, a UserWarning, and the parameters are still built (other vehicles
    exist). m_L = 100 on the 0.2 kg drone passed without a word before."""
    with pytest.warns(hl.errors.PlausibilityWarning, match=match):
        P = hl.QuadLoadParams(**kwargs)
    assert issubclass(hl.errors.PlausibilityWarning, UserWarning)
    assert all(getattr(P, k) == (v if k != "J_B" else P.J_B) for k, v in kwargs.items())


def test_plausible_parameters_do_not_warn():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hl.QuadLoadParams()                                          # Table 2 (J3 = J1 + J2 exactly)
        hl.QuadLoadParams(m_L=0.3)                                   # the comparison study's heaviest load
        hl.QuadLoadParams(m_B=1.5, m_L=0.5, J_B=(0.03, 0.03, 0.05), l=2.0, g=1.62)   # a larger drone on the Moon


def test_params_defaults_are_table2():
    P = hl.QuadLoadParams()
    assert (P.m_B, P.m_L, P.l, P.g) == (0.2, 0.1, 1.0, 9.81)
    np.testing.assert_array_equal(P.J, np.diag([2e-3, 2e-3, 4e-3]))


@pytest.mark.parametrize("x, u, match", [
    (np.zeros(18), np.zeros(4), r"x must have shape \(19,\) or \(N, 19\) .*got shape \(18,\)"),
    (hl.paper_initial_state(), np.zeros(3), r"u must have shape \(4,\) or \(N, 4\) .*got shape \(3,\)"),
    (np.where(np.arange(19) == 7, np.nan, hl.paper_initial_state()), np.zeros(4), r"x contains NaN or Inf \(row 0: .*nan"),
    (hl.paper_initial_state() * np.r_[1.01, np.ones(18)], np.zeros(4),
     r"\|‖q‖ - 1\| = 1.000e-02 exceeds tol .*the quaternion q = x\[0:4\] must have unit norm"),
    (hl.paper_initial_state() * np.r_[np.ones(15), 1.001, np.ones(3)], np.zeros(4),
     r"\|‖p‖ - 1\| = 1.000e-03 exceeds tol .*the cable direction p = x\[13:16\] must have unit norm"),
    (hl.paper_initial_state() + np.r_[np.zeros(18), 0.1], np.zeros(4),
     r"\|\(p, omega\)\| = .* exceeds tol .*omega = x\[16:19\] must be orthogonal to p"),
    (hl.paper_initial_state(), [np.inf, 0, 0, 0], r"u contains NaN or Inf \(\[inf, 0.0, 0.0, 0.0\]\)"),
    (np.array(["a"] * 19), np.zeros(4), r"x must hold real numbers \(float64\); got dtype <U1"),
])
def test_bad_states_raise(model, x, u, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        model.dynamics(x, u)
