"""The MuJoCo plant (optional extra, installed in CI)."""
import numpy as np
import pytest
import scipy.integrate

import hierlin as hl
from hierlin.control.baselines import SampledDataController
from hierlin.sim.mujoco import MujocoPlant
from conftest import random_states


@pytest.fixture(scope="module")
def plant():
    return MujocoPlant(hl.QuadLoadParams())


def test_conversions_round_trip(plant):
    rng = np.random.default_rng(31)
    for x in random_states(rng, 50, spread=0.8):
        y = plant.from_mujoco(*plant.to_mujoco(x))
        if y[0] * x[0] < 0:
            y[0:4] *= -1
        np.testing.assert_allclose(y, x, atol=1e-12)
        qpos, qvel = plant.to_mujoco(y)
        q2, v2 = plant.to_mujoco(plant.from_mujoco(qpos, qvel))
        np.testing.assert_allclose(q2[0:3], qpos[0:3], atol=1e-12)
        np.testing.assert_allclose(v2[0:6], qvel[0:6], atol=1e-12)


def test_open_loop_agrees_with_the_ode(plant, model):
    """Constant input for 2 s from a swinging, rotating state: MuJoCo's RK4 at 1 ms against
    DOP853 at rtol 1e-12 on eqs. (1)-(7): max state difference below 1e-7 (measured 1.4e-8;
    the load position 6e-11 m)."""
    x0 = hl.paper_initial_state()
    x0[16:19] = [0.3, -0.2, 0.0]
    x0[4:7] = [0.1, 0.05, -0.1]
    u = np.array([2.9, 1e-4, -2e-4, 5e-5])
    plant.reset(x0)
    assert plant.step(u, 2000)
    sol = scipy.integrate.solve_ivp(lambda t, x: model.dynamics_unchecked(x, u), (0, 2.0), x0,
                                    method="DOP853", rtol=1e-12, atol=1e-13)
    assert np.abs(plant.state() - sol.y[:, -1]).max() < 1e-7


def test_saddle_flight_in_mujoco(model, ctrl7):
    """The sampled-data law flies the T = 7 saddle in MuJoCo at 500 Hz and converges: its
    last-period error equals the ODE run's (1.84 cm, the transient of the ideal law itself)."""
    sd = SampledDataController(ctrl7, 500)
    res = hl.simulate(model, sd, hl.paper_initial_state(), t_end=21.0, plant="mujoco", control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.settings["plant"] == "mujoco"
    err = res.tracking_error(14.0).max()
    assert err < 0.025
    assert res.tracking_error(20.0).max() < res.tracking_error(14.0)[:10].max()  # still converging
    assert np.all(res.tension > 0)


def test_mujoco_needs_a_rate(model, ctrl7):
    with pytest.raises(hl.InvalidInputError, match="control_rate"):
        hl.simulate(model, ctrl7, hl.paper_initial_state(), t_end=1.0, plant="mujoco")
