"""The MuJoCo plant (optional extra, installed in CI)."""
import numpy as np
import pytest
import scipy.integrate

import hierlin as hl
from hierlin.control.baselines import SampledDataController
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.state import QUAT
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.sim.mujoco import MujocoPlant
from conftest import random_states
from tolerances import roundoff

#: The round trip state -> (qpos, qvel) -> state: to_mujoco's rotations (quat_to_rot, the cable's
#: frame, R^T R_load, rot_to_quat, ~175 operations) and from_mujoco's (two norms, two rotations,
#: the projection of omega, ~190), at condition 10 (_rot_from_to divides by 1 + (-e3, p), >= 0.2
#: for these states): roundoff(400, condition=10) = 4.4e-13 of the entries' size.
ROUND_TRIP = roundoff(400, condition=10)


@pytest.fixture(scope="module")
def plant():
    return MujocoPlant(hl.QuadLoadParams())


def test_conversions_round_trip(plant):
    rng = np.random.default_rng(31)
    for x in random_states(rng, 50, spread=0.8):
        y = plant.from_mujoco(*plant.to_mujoco(x))
        if y[0] * x[0] < 0:
            y[0:4] *= -1
        np.testing.assert_allclose(y, x, atol=ROUND_TRIP * max(1.0, np.abs(x).max()))
        qpos, qvel = plant.to_mujoco(y)
        q2, v2 = plant.to_mujoco(plant.from_mujoco(qpos, qvel))
        np.testing.assert_allclose(q2[0:3], qpos[0:3], atol=ROUND_TRIP * max(1.0, np.abs(qpos).max()))
        np.testing.assert_allclose(v2[0:6], qvel[0:6], atol=ROUND_TRIP * max(1.0, np.abs(qvel).max()))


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
    # tol: the two formulations differ by MuJoCo's load inertia (1e-9 kg m^2, mjcf): eps = I / (m_L l^2) = 1e-8
    # of the swing's angular acceleration, eps (1 + l) int|omega'| dt = 1e-8 * 2 * 1.53 = 3.1e-8 in omega and v_L;
    # RK4's truncation at 1 ms on this solution (3e-12, the same ODE by RK4) and DOP853's error control
    # (ode_bound(1e-12, 1e-13, 39 steps, 2.6) = 1e-10) below it: 1e-7 kept
    assert np.abs(plant.state() - sol.y[:, -1]).max() < 1e-7


def test_saddle_flight_in_mujoco(model, ctrl7):
    """The sampled-data law flies one period of the T = 7 saddle in MuJoCo at 500 Hz, and the
    flight equals the ODE plant's sample-and-hold run with the same law, instant by instant:
    both integrate eqs. (1)-(7) by RK4 at 1 ms with the same held inputs, so they differ by
    the two formulations' integration and rounding errors only (the open loop agrees to 1.4e-8
    over 2 s; 3.5e-7 in the state over 21 s, 5e-8 in u were measured over three periods).
    Bounded at 1e-5, three orders below the tracking error the two runs share to 1e-6 m. One
    period (not the paper's three) because the equality is what this test adds: that the
    held law converges over three periods is the ODE plant's test
    (test_conditions.py::test_sampled_data_variant_at_100_hz)."""
    sd = SampledDataController(ctrl7, 500)
    res = hl.fly(model, sd, hl.paper_initial_state(), t_end=7.0, plant="mujoco", control_rate=500)
    ode = hl.fly(model, sd, hl.paper_initial_state(), t_end=7.0, control_rate=500)
    assert res.status is hl.Status.COMPLETED and res.settings["plant"] == "mujoco"
    assert ode.status is hl.Status.COMPLETED and ode.settings.get("plant") != "mujoco"
    # tol: each instant k dt + n timestep (MuJoCo) against (k + 1) dt: three roundings of t <= 7 s, at most
    # 3 ulp(7) / 2 = 1.3e-15; 1e-12 kept
    np.testing.assert_allclose(res.t, ode.t, rtol=0, atol=1e-12)
    x_mj, x_ode = res.x.copy(), ode.x.copy()
    x_mj[:, QUAT] *= np.sign(np.sum(x_mj[:, QUAT] * x_ode[:, QUAT], axis=1))[:, None]  # q and -q: one attitude
    assert np.abs(x_mj - x_ode).max() < 1e-5
    assert np.abs(res.u - ode.u).max() < 1e-5
    err = res.tracking_error(6.0).max()
    assert err == pytest.approx(ode.tracking_error(6.0).max(), abs=1e-6)
    assert err < res.tracking_error(0.0)[:10].max()  # converging
    assert np.all(res.tension > 0)


def test_mujoco_needs_a_rate(model, ctrl7):
    with pytest.raises(hl.InvalidInputError, match="control_rate"):
        hl.fly(model, ctrl7, hl.paper_initial_state(), t_end=1.0, plant="mujoco")


# ---------------------------------------------------------------- rotors and motors in MuJoCo
def test_rotor_actuators_are_the_layout(model):
    rotors = hl.RotorQuadLoad(tau=0.03)
    mj = MujocoPlant(model.params, rotors=rotors)
    m = mj.model
    assert m.nu == 4 and m.na == 4
    mujoco = mj.mujoco
    for i in range(4):
        assert m.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_FILTER and m.actuator_dynprm[i, 0] == 0.03
        np.testing.assert_allclose(m.actuator_gear[i], [0, 0, 1, 0, 0, -rotors.layout.spins[i] * rotors.layout.kappa])
        np.testing.assert_allclose(m.site_pos[m.actuator_trnid[i, 0]], rotors.layout.positions[i])
    with pytest.raises(hl.InvalidInputError, match="stable RK4 step"):
        MujocoPlant(model.params, timestep=0.1, rotors=rotors)


def test_rotors_open_loop_agree_with_the_ode(model):
    """A constant command for 2 s from a swinging, rotating state, the motors off their steady
    state: MuJoCo's RK4 at 1 ms integrates the activations (the rotor thrusts) with the bodies,
    so it agrees with DOP853 on RotorQuadLoad's ODE as the bare vehicle does (below 1e-7;
    measured 1.5e-8, the thrusts to 1e-15: their filter is linear)."""
    rotors = hl.RotorQuadLoad(limits=None)
    mj = MujocoPlant(model.params, rotors=rotors)
    x0 = hl.paper_initial_state()
    x0[16:19] = [0.3, -0.2, 0.0]
    x0[4:7] = [0.1, 0.05, -0.1]
    x0 = rotors.extend_state(x0)
    u = np.array([3.2, 1e-3, -2e-3, 5e-4])
    mj.reset(x0)
    assert mj.step(u, 2000)
    sol = scipy.integrate.solve_ivp(lambda t, x: rotors.dynamics_unchecked(x, u), (0, 2.0), x0,
                                    method="DOP853", rtol=1e-12, atol=1e-13)
    d = np.abs(mj.state() - sol.y[:, -1])
    # tol: as the bare vehicle's: MuJoCo's load inertia, eps (1 + l) int|omega'| dt = 1e-8 * 2 * 2.41 = 4.8e-8, RK4
    # and DOP853 below 1e-9: 1e-7 kept; the thrusts' filter transient has decayed by e^(-2 s / tau) = e^(-100) in
    # both, leaving each thrust at its command's allocation to a few roundings (FEW_OPS): 1e-12 kept
    assert d.max() < 1e-7 and d[19:23].max() < 1e-12


@pytest.mark.parametrize("ratio", [None, 1.2], ids=["unlimited", "saturating"])
def test_rotor_flight_in_mujoco_is_the_ode_flight(model, ratio):
    """The hierarchical law on the T = 7 saddle with rotors (unlimited, and limits at 1.2 x
    hover that clip most commands from the first second on) for 5 s at 100 Hz: MuJoCo and the
    ODE plant's sample-and-hold loop, both RK4 at 1 ms with the same held commands allocated and
    saturated by the same RotorQuadLoad, agree instant by instant as the bare vehicle's flights
    do: bounded at 1e-5 (measured 2.7e-7 unlimited, 9e-7 saturating in the state; 2.4e-6 in
    u)."""
    from hierlin.quadload.flatness import reference_state
    ref = hl.Saddle(7.0)
    ctrl = hl.HierarchicalController(model, ref)
    plant = hl.RotorQuadLoad(limits=None if ratio is None else hl.RotorLimits.from_hover(ratio=ratio))
    x0 = plant.extend_state(reference_state(ref, 0.0))
    res = hl.fly(plant, ctrl, x0, 5.0, plant="mujoco", control_rate=100)
    ode = hl.fly(plant, ctrl, x0, 5.0, control_rate=100, integrator="python")
    assert res.status is hl.Status.COMPLETED and ode.status is hl.Status.COMPLETED
    assert res.settings["plant"] == "mujoco" and res.x.shape == (501, 23)
    x_mj, x_ode = res.x.copy(), ode.x.copy()
    x_mj[:, 0:4] *= np.sign(np.sum(x_mj[:, 0:4] * x_ode[:, 0:4], axis=1))[:, None]
    assert np.abs(x_mj - x_ode).max() < 1e-5
    assert np.abs(res.u - ode.u).max() < 1e-5
    if ratio is not None:
        assert res.x[:, 19:23].max() == pytest.approx(plant.limits.t_max, abs=1e-6)  # saturated


_CONDITIONS = {
    "delay, noise, limits": (dict(delay=0.02, noise=MeasurementNoise(position=1e-3, seed=2),
                                  limits=ActuatorLimits(f_max=6.0)), 1e-5),
    "constant forces": (dict(disturbance=Disturbance(load=(0.03, 0.0, 0.0), drone=(0.0, 0.05, 0.0))), 1e-5),
    "drag and wind": (dict(aero=hl.Aerodynamics(wind=hl.Wind(mean=(2.0, 0.0, 0.0)))), 1e-3),
}


@pytest.mark.parametrize("name", list(_CONDITIONS))
def test_mujoco_flies_the_held_loops_conditions(model, name):
    """Delay, seeded noise and limits measured and applied as the Python hold does (the same
    draws: the states agree to MuJoCo's integration error, measured 2.4e-7 over 5 s); forces
    at the bodies' centres (constant: 1.0e-6); drag and wind held over each 1 ms MuJoCo step at
    their extrapolated midpoint (1.5e-4 over 5 s; a value held from the step's start lagged
    the drag into a 5.6 cm bias)."""
    kwargs, tol = _CONDITIONS[name]
    ref = hl.Saddle(7.0)
    x0 = reference_state(ref, 0.0)
    runs = [hl.fly(model, hl.SampledDataController(hl.HierarchicalController(model, ref), 100.0), x0, 5.0,
                        control_rate=100, plant=plant, **kwargs) for plant in ("ode", "mujoco")]
    assert all(r.status is hl.Status.COMPLETED for r in runs)
    assert runs[1].settings["plant"] == "mujoco" and runs[1].settings["delay"] == kwargs.get("delay", 0.0)
    assert np.abs(runs[0].x - runs[1].x).max() < tol


def test_mujoco_refuses_what_it_would_drop_and_records_the_vehicle(model, ctrl7):
    """max_substep is the Python hold's (MuJoCo steps by timestep), a turbulence shorter than
    the run is refused before flying (as the other held loops refuse it); the settings name the
    vehicle flown."""
    with pytest.raises(hl.InvalidInputError, match="max_substep"):
        hl.fly(model, ctrl7, hl.paper_initial_state(), 0.1, plant="mujoco", control_rate=100, max_substep=1e-4)
    aero = hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden(duration=1.0)))
    with pytest.raises(hl.InvalidInputError, match="raise Dryden"):
        hl.fly(model, ctrl7, hl.paper_initial_state(), 2.0, plant="mujoco", control_rate=100, aero=aero)
    res = hl.fly(model, ctrl7, hl.paper_initial_state(), 0.05, plant="mujoco", control_rate=100)
    assert res.settings["plant"] == "mujoco" and res.settings["vehicle"] == "QuadLoad"
