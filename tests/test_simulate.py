import json
import re

import numpy as np
import pytest

import hierlin as hl


def test_paper_run_is_exactly_linear(paper_run):
    """Fig. 7: over three periods at T = 7 from eq. (18), h_i - L_i stays at integrator level."""
    assert paper_run.status is hl.Status.COMPLETED
    assert paper_run.t[-1] == pytest.approx(21.0)
    assert np.all(paper_run.max_deviation <= 1e-8), paper_run.max_deviation
    # the outputs themselves are O(1): the deviation is not small because h is
    assert np.abs(paper_run.h).max() > 2.9


def test_paper_run_norms_and_monitors(paper_run):
    """Fig. 6: the constraints hold; Fig. 3: beta1 and det beta2 stay positive."""
    x = paper_run.x
    assert np.abs(np.linalg.norm(x[:, 0:4], axis=1) - 1).max() <= 1e-9
    assert np.abs(np.linalg.norm(x[:, 13:16], axis=1) - 1).max() <= 1e-9
    assert np.abs(np.sum(x[:, 13:16] * x[:, 16:19], axis=1)).max() <= 1e-9
    assert paper_run.beta1.min() > 0 and paper_run.det_beta2.min() > 0
    assert paper_run.tension.min() > 0


def test_paper_run_converges_to_reference(paper_run):
    assert np.abs(paper_run.h[-1]).max() < 1e-3


def test_result_remembers_how_it_was_made(paper_run):
    s = paper_run.settings
    assert (s["method"], s["rtol"], s["atol"]) == ("DOP853", 1e-10, 1e-12)
    assert s["params"]["m_B"] == 0.2 and len(s["gains"]) == 4
    assert "Saddle" in s["reference"] and s["hierlin_version"] == hl.__version__
    json.dumps(s)  # serializable


def test_linear_response_is_the_matrix_exponential(paper_run, ctrl7):
    # the stored L_i are exp((A+BF) t) xi(0): check against an independent integration of the
    # linear ODE with a tight RK45
    import scipy.integrate

    M = ctrl7.closed_loop[1]
    sol = scipy.integrate.solve_ivp(lambda t, z: M @ z, (0, 21), paper_run.xi[1][0],
                                    t_eval=paper_run.t, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(paper_run.linear[1], sol.y.T, atol=1e-9)


def test_transient_from_eq18_at_T6_meets_R33(model):
    """From eq. (18) the T = 6 transient tilts the drone to R(3,3) = 0 (thrust horizontal): the
    run must stop there and say so, not return NaN."""
    ctrl = hl.HierarchicalController(model, hl.Saddle(6.0))
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=18.0)
    assert res.status is hl.Status.SINGULAR_DECOUPLING
    assert "R(3,3)" in res.message
    assert 2.0 < res.t_final < 3.0
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.u))
    with pytest.raises(hl.SimulationError) as err:
        hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=18.0, throw=True)
    assert err.value.result.status is hl.Status.SINGULAR_DECOUPLING


def test_free_fall_reference_stops_at_N1(model):
    """A hover reference far below the load: v1 = -h1 - ... asks for more downward acceleration
    than gravity, N1 = v1 + g + z_d'' < 0 at once: the cable cannot stay taut. The run starts on
    the singular side of N1, a condition of the decoupling matrix (det beta2 has N1 as a factor),
    so it ends at t = 0 with SINGULAR_DECOUPLING, naming N1 first among the violated conditions
    (zero thrust and the tension follow from it)."""
    ctrl = hl.HierarchicalController(model, hl.Hover(position=(0, 0, -20.0)))
    res = hl.simulate(model, ctrl, hl.paper_initial_state(), t_end=5.0)
    assert res.status is hl.Status.SINGULAR_DECOUPLING
    assert res.t_final == 0.0
    assert re.search(r"the initial state is singular: N1 \(", res.message), res.message  # N1 listed first


def test_bad_simulation_arguments(model, ctrl7):
    x0 = hl.paper_initial_state()
    with pytest.raises(hl.InvalidInputError, match="t_end"):
        hl.simulate(model, ctrl7, x0, t_end=-1.0)
    with pytest.raises(hl.InvalidInputError, match="method"):
        hl.simulate(model, ctrl7, x0, t_end=1.0, method="Euler")
    with pytest.raises(hl.InvalidInputError, match="x0"):
        hl.simulate(model, ctrl7, np.tile(x0, (2, 1)), t_end=1.0)
    with pytest.raises(hl.InvalidInputError, match="t_eval"):
        hl.simulate(model, ctrl7, x0, t_end=1.0, t_eval=[0.5, 0.2])


@pytest.mark.parametrize("poles", [None, [-1.0, -1.0], [-0.5, -0.5, -2.0, -2.0, -3.0, -3.0],
                                   [-0.3, -0.9, -1.2, -2.0, -2.5, -4.0]])
def test_linear_response_equals_expm(poles):
    """L_i(t) = exp(M t) xi0 by the eigendecomposition (well-conditioned V) or expm (repeated
    poles): equal to scipy.linalg.expm at every time to 1e-12 relative."""
    import scipy.linalg

    from hierlin.engine.gains import closed_loop_matrix, lqr_gain, pole_gain
    from hierlin.sim.api import linear_response

    F = lqr_gain(6) if poles is None else pole_gain(poles)
    M = closed_loop_matrix(F)
    rng = np.random.default_rng(len(poles or []))
    xi0 = rng.normal(size=M.shape[0]) * 3
    t = np.sort(rng.uniform(0, 30, 200))
    expect = scipy.linalg.expm(t[:, None, None] * M[None]) @ xi0
    got = linear_response(M, xi0, t)
    assert np.max(np.abs(got - expect)) <= 1e-12 * np.abs(xi0).max()
