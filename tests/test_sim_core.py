"""One simulation core: the compiled and the SciPy loops agree on every reference kind and on
fuzzed states, trial steps never end a run, no loop passes t_end, every baseline runs in every
loop (or is refused with a clear error where a loop cannot take it)."""

import numpy as np
import pytest

import hierlin as hl
from conftest import SHIPPED_REFERENCES
from hierlin.quadload.flatness import reference_state
from tolerances import run_ode_bound, two_runs_ode_bound

MODEL = hl.QuadLoad()
P = MODEL.params

REFERENCES = SHIPPED_REFERENCES


def test_compiled_loop_tracks_every_reference_kind_like_the_scipy_loop(flight):
    """The C reference is the reference (never zeros): same status, final states equal to the
    two runs' integration bounds (both DOP853 at rtol 1e-10, atol 1e-12: each within its
    run_ode_bound of the exact closed loop, 5e-9..1e-7 here; they need not take the same steps:
    the Step flight's compiled loop takes 133 where SciPy's takes 135, 4.5e-10 apart)."""
    name, ref, ctrl, x0 = flight
    t_end = 6.0
    a = hl.simulate(MODEL, ctrl, x0, t_end, integrator="python")
    b = hl.simulate(MODEL, ctrl, x0, t_end, integrator="compiled")
    assert a.status is b.status is hl.Status.COMPLETED, (a.message, b.message)
    assert b.t_final == t_end and b.t[-1] == t_end
    np.testing.assert_allclose(b.x_final, a.x_final, rtol=0, atol=two_runs_ode_bound(a, b))
    assert np.max(b.max_deviation) < run_ode_bound(b)  # |h - L| against the closed form
    # the kernel's reference is the Python one: h2 = x_L1 - x_d, h3 = x_L2 - y_d, h1 = x_L3 - z_d
    r = ref(b.t)
    # tol: h from the kernel's C jet, x_L - x_d from Python's: the law's outputs two ways, law_roundoff(x_L)
    # <= 4.1e-10 here (measured: 9e-16); 1e-9 kept, looser
    np.testing.assert_allclose(b.h[:, [1, 2, 0]], b.x[:, 7:10] - r[:, :3], rtol=0, atol=1e-9)


def _fuzzed_states(n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.normal(size=4) * [1, 0.3, 0.3, 0.3]
        q /= np.linalg.norm(q)
        p = rng.normal(size=3) + [0, 0, -1.5]
        p /= np.linalg.norm(p)
        w = rng.normal(size=3) * 0.8
        w -= (w @ p) * p
        out.append(np.concatenate([q, rng.normal(size=3) * 0.5, rng.normal(size=3), rng.normal(size=3) * 0.8, p, w]))
    return out


def test_equal_statuses_on_forty_fuzzed_states_in_both_loops():
    """Random states (some on the singular side, some with a slack cable at t = 0): the
    compiled loop decides exactly as the SciPy loop, by the same mechanism."""
    ref = hl.Saddle(7.0)
    ctrl = hl.HierarchicalController(MODEL, ref, backend="compiled")
    statuses = []
    for x0 in _fuzzed_states(40, 7):
        a = hl.simulate(MODEL, ctrl, x0, 1.0, integrator="python")
        b = hl.simulate(MODEL, ctrl, x0, 1.0, integrator="compiled")
        assert a.status is b.status, (a.message, b.message)
        assert abs(a.t_final - b.t_final) < 1e-6, (a.message, b.message)
        if a.status is not hl.Status.COMPLETED:
            assert np.all(np.isfinite(b.x_final))
        else:
            np.testing.assert_allclose(b.x_final, a.x_final, rtol=0, atol=two_runs_ode_bound(a, b))
        statuses.append(a.status)
    # the fuzz reaches both branches
    assert hl.Status.COMPLETED in statuses and len(set(statuses)) >= 2


def test_load_above_the_drone_is_refused_by_both_loops():
    x0 = hl.hover_state([0, 0, 0])
    x0[13:16] = [0, 0, 1.0]
    ctrl = hl.HierarchicalController(MODEL, hl.Hover(), backend="compiled")
    for integrator in ("python", "compiled"):
        res = hl.simulate(MODEL, ctrl, x0, 1.0, integrator=integrator)
        assert res.status is not hl.Status.COMPLETED and res.t_final == 0.0, res.message


def test_a_singular_trial_step_does_not_end_the_run():
    """The SciPy solver's trial point can be singular where the trajectory is not: the step is
    rejected and retried, never reported (was SINGULAR_DECOUPLING at 0.805 s citing t = 3.306)."""
    ref = hl.Step((0, 0, 0), (3, 0, 1), t0=1, duration=3)
    ctrl = hl.HierarchicalController(MODEL, ref)
    x0 = reference_state(ref, 0.0, P)
    res = hl.simulate(MODEL, ctrl, x0, 6.0)
    assert res.status is hl.Status.COMPLETED, res.message
    assert np.max(res.max_deviation) < run_ode_bound(res)  # 136 steps: 4.1e-8; measured 1.0e-9


@pytest.mark.parametrize("kw", [
    {},
    {"integrator": "compiled"},
    {"control_rate": 1.0},
    {"control_rate": 3.0},
    {"control_rate": 1e-3},
    {"control_rate": 1e-6},
    {"control_rate": 100.0, "delay": 0.02},
])
def test_no_loop_goes_past_t_end(kw):
    ctrl = hl.HierarchicalController(MODEL, hl.Hover((0, 0, 0.1)), backend="compiled")
    t_end = 1.5
    res = hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), t_end, **kw)
    assert res.ok, res.message
    assert res.t_final == t_end and res.t[-1] == t_end
    assert np.all(res.t <= t_end)
    np.testing.assert_array_equal(res.x_final, res.x[-1])


def test_sample_and_hold_final_period_is_cut_at_t_end():
    """t_end = 1.5 at 1 Hz: two periods, the second 0.5 s long; equal to a 2 Hz run at the
    instants they share is not expected, but the state at 1.5 s equals integrating the held
    input of t = 1 for 0.5 s (checked against the SciPy loop with that input held)."""
    ctrl = hl.HierarchicalController(MODEL, hl.Hover((0, 0, 0.1)))
    res = hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), 1.5, control_rate=1.0)
    assert res.t.tolist() == [0.0, 1.0, 1.5]
    from scipy.integrate import solve_ivp

    x1 = res.x[1]
    u1 = ctrl(1.0, x1)
    sol = solve_ivp(lambda t, x: MODEL.dynamics_unchecked(x, u1), (1.0, 1.5), x1, rtol=1e-12, atol=1e-12)
    # tol: at hover with a vertical thrust and no moments the motion is a uniform acceleration along z,
    # quadratic in t: RK4 and DOP853 are exact on it (rk4_bound's constant is 0). Left: the rounding of
    # 500 RK4 substeps, roundoff(10 * 500, scale=1) = 1.6e-13, and solve_ivp's ode_bound(1e-12, 1e-12,
    # 4 steps, 1) = 8e-12 (measured: 1.4e-15); 1e-9 kept, looser
    np.testing.assert_allclose(res.x_final, sol.y[:, -1], rtol=0, atol=1e-9)


BASELINES = {
    "hover-lqr": lambda ref: hl.HoverLQR(MODEL, ref),
    "hover-lqr-ff": lambda ref: hl.HoverLQR(MODEL, ref, feedforward=True),
    "geometric": lambda ref: hl.GeometricController(MODEL, ref),
    "sampled-data": lambda ref: hl.SampledDataController(hl.HierarchicalController(MODEL, ref), 100.0),
}


@pytest.mark.parametrize("kind", sorted(BASELINES))
def test_each_baseline_in_every_loop(kind):
    ref = hl.Hover((0.3, 0.0, 0.2))
    ctrl = BASELINES[kind](ref)
    x0 = hl.hover_state([0, 0, 0])
    cont = hl.fly(MODEL, ctrl, x0, 2.0, max_step=0.01)
    assert cont.ok, cont.message
    assert cont.h.shape == (len(cont.t), 4) and np.all(np.isfinite(cont.h))
    held = hl.fly(MODEL, ctrl, x0, 2.0, control_rate=100.0)
    assert held.ok, held.message
    e0 = np.linalg.norm(x0[7:10] - [0.3, 0, 0.2])
    for res in (cont, held):  # each moves the load toward the target (the laws differ in speed)
        assert np.linalg.norm(res.x_final[7:10] - [0.3, 0, 0.2]) < 0.9 * e0
    # the held run at 100 Hz is close to the continuous one (a first-order hold error)
    assert np.linalg.norm(held.x_final[7:10] - cont.x_final[7:10]) < 0.05
    with pytest.raises(hl.InvalidInputError, match="compiled kernel"):
        hl.simulate(MODEL, ctrl, x0, 2.0, integrator="compiled")


@pytest.mark.parametrize("kind", sorted(BASELINES))
def test_each_baseline_in_mujoco(kind):
    pytest.importorskip("mujoco")
    ref = hl.Hover((0.3, 0.0, 0.2))
    ctrl = BASELINES[kind](ref)
    res = hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), 1.0, control_rate=100.0, plant="mujoco")
    assert res.ok, res.message
    assert res.t_final == 1.0


def test_a_slack_cable_is_found_by_every_loop():
    """A 2 m drop in 0.8 s asks the load to fall faster than g (the reference's acceleration peaks
    at 41 m/s², Step's degree-13 blend): the cable goes slack mid-flight. Both ODE loops locate the
    tension's zero at the same instant (SLACK_CABLE); the held loop stops within one control
    period of it, at the plant's monitor or at the law's own refusal of the same event (N1, the
    thrust direction's normal acceleration, vanishes with the tension: SINGULAR_DECOUPLING)."""
    ref = hl.Step(start=(0, 0, 0), end=(0, 0, -2.0), t0=0.3, duration=0.8)
    ctrl = hl.HierarchicalController(MODEL, ref)
    x0 = hl.hover_state([0, 0, 0])
    a = hl.simulate(MODEL, ctrl, x0, 2.0, integrator="python")
    b = hl.simulate(MODEL, ctrl, x0, 2.0, integrator="compiled")
    c = hl.fly(MODEL, ctrl, x0, 2.0, control_rate=500.0)
    assert a.status is b.status is hl.Status.SLACK_CABLE, (a.message, b.message)
    assert 0.3 < a.t_final < 1.1  # mid-flight, during the drop
    assert c.status in (hl.Status.SLACK_CABLE, hl.Status.SINGULAR_DECOUPLING), c.message
    # tol: both ODE loops locate a stop by brentq on a step's dense output, xtol 1e-12 and rtol 1e-15
    # (events.Watch._located; the compiled loop hands that step to the SciPy loop): 2 (1e-12 + 1e-15 t) apart,
    # plus the shift of the monitor's zero by the two runs' state difference (two_runs_ode_bound, ~1e-8) over
    # the tension's rate (~50 N/s against 1 N of tension): 1e-9
    assert abs(a.t_final - b.t_final) < 1e-9
    # tol: the held loop stops at the first control instant k / 500 at or after the event it sees (within one
    # period of the ODE loops' located zero, the held input shifting it by less than a period), plus the instant's
    # rounding (ulp(2) = 4.4e-16) and the located stop's 1e-12 xtol
    assert abs(c.t_final - a.t_final) <= 1 / 500 + 1e-12


def test_options_objects_and_shorthand_are_one_thing():
    from hierlin.sim.conditions import SampleAndHold, Solver

    ctrl = hl.HierarchicalController(MODEL, hl.Hover((0, 0, 0.1)))
    x0 = hl.hover_state([0, 0, 0])
    a = hl.simulate(MODEL, ctrl, x0, 0.5, solver=Solver(rtol=1e-8, atol=1e-10))
    b = hl.fly(MODEL, ctrl, x0, 0.5, rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(a.x, b.x)
    c = hl.simulate(MODEL, ctrl, x0, 0.5, sampling=SampleAndHold(50.0))
    d = hl.fly(MODEL, ctrl, x0, 0.5, control_rate=50.0)
    np.testing.assert_array_equal(c.x, d.x)
    # an option is given once: simulate takes the object, fly its fields, neither both
    with pytest.raises(TypeError, match="rtol"):
        hl.simulate(MODEL, ctrl, x0, 0.5, solver=Solver(), rtol=1e-8)
    with pytest.raises(TypeError, match="solver"):
        hl.fly(MODEL, ctrl, x0, 0.5, solver=Solver(), rtol=1e-8)
    with pytest.raises(hl.InvalidInputError, match="needs control_rate"):
        hl.fly(MODEL, ctrl, x0, 0.5, max_substep=1e-3)
    with pytest.raises(hl.InvalidInputError, match="max_substep"):
        hl.fly(MODEL, ctrl, x0, 0.5, control_rate=10, max_substep=0)
    with pytest.raises(hl.InvalidInputError, match="max_step"):
        hl.fly(MODEL, ctrl, x0, 0.5, max_step=float("nan"))
    with pytest.raises(hl.InvalidInputError, match="samples"):
        hl.simulate(MODEL, ctrl, x0, 1e12)


def test_a_plant_that_breaks_the_contract_is_refused_by_name():
    class NoPlant:
        state_dim = 19

    ctrl = hl.HierarchicalController(MODEL, hl.Hover())
    with pytest.raises(hl.InvalidInputError, match="dynamics_unchecked"):
        hl.simulate(NoPlant(), ctrl, hl.hover_state([0, 0, 0]), 1.0)
    with pytest.raises(hl.InvalidInputError, match="control_unchecked"):
        hl.simulate(MODEL, object(), hl.hover_state([0, 0, 0]), 1.0)


# ---------------------------------------------------------------- found by the reviews
def test_two_systems_with_one_law_get_two_kernels():
    """The compiled loop integrates the dynamics in the kernel: a state the output does not see
    (b' = rate) must not be flown with another system's rate."""
    import symengine as se

    finals = []
    for rate in (1, 3):
        S = hl.ControlAffineSystem.from_fields("demo", ["x", "v", "b"], ["u"],
                                               lambda s, r=rate: ([s[1], 0, se.Integer(r)], [[0, 1, 0]]))
        c = hl.LinearizingController(hl.linearize(S, [hl.Layer((S.states[0] - hl.signal("x_d"),), ("u",))]),
                                     hl.Hover((1, 0, 0)), backend="compiled")
        a = hl.simulate(S, c, [0.0, 0.0, 0.0], 2.0, integrator="python")
        b = hl.simulate(S, c, [0.0, 0.0, 0.0], 2.0, integrator="compiled")
        np.testing.assert_allclose(b.x_final, a.x_final, rtol=0, atol=two_runs_ode_bound(a, b))
        finals.append(b.x_final[2])
    # tol: b = rate t is linear in t, exact for DOP853; the rounding of its update (~15 operations a step)
    # over 11 steps: roundoff(165) = 2.9e-14 relative; 1e-12 kept, looser
    np.testing.assert_allclose(finals, [2.0, 6.0], rtol=1e-12)


class _Failing:
    """A user's controller that fails after t = 0.3 s in a chosen way."""

    def __init__(self, how):
        self.base = hl.HierarchicalController(MODEL, hl.Hover())
        self.reference, self.how, self.resets = hl.Hover(), how, 0

    def reset(self):
        self.resets += 1

    def __call__(self, t, x):
        return self.control_unchecked(t, x)

    def control_unchecked(self, t, x):
        if t > 0.3:
            if self.how == "nan":
                return np.full(4, np.nan)
            if self.how == "refuse":
                raise hl.SingularStateError("my own condition")
            raise ValueError("my reference has no value here")
        u = self.base.control_unchecked(t, x)
        if self.how == "mutate":
            x[:] = 1e3  # a controller that writes into its argument after using it
        return u


@pytest.mark.parametrize("how, status", [("nan", hl.Status.NONFINITE_CONTROL),
                                         ("refuse", hl.Status.SINGULAR_DECOUPLING),
                                         ("raise", hl.Status.CONTROLLER_ERROR)])
def test_a_failing_controller_ends_every_loop_with_one_status(how, status):
    x0 = hl.hover_state([0, 0, 0])
    loops = [{}, {"control_rate": 50.0}, {"control_rate": 50.0, "plant": "mujoco"}]
    for kw in loops:
        c = _Failing(how)
        res = hl.fly(MODEL, c, x0, 1.0, **kw)
        assert res.status is status, (kw, res.message)
        # tol: the SciPy loop crawls up to 0.3: every step past it is rejected until the step is below
        # SciPy's floor of 10 ulp of t, so it stops within 50 ulp(0.3) = 2.8e-15 of it (measured: 0.3); the
        # held loops at the instant 16 x 0.02 rounded once, ulp(0.32) = 5.6e-17; 1e-9 and 1e-12 kept, looser
        assert 0.3 - 1e-9 <= res.t_final <= 0.32 + 1e-12, (kw, res.t_final)
        assert c.resets == 1 and np.all(np.isfinite(res.x)) and res.t[-1] == res.t_final
    with pytest.raises(hl.SimulationError) as err:
        hl.simulate(MODEL, _Failing(how), x0, 1.0, throw=True)
    assert err.value.result.status is status and len(err.value.result.t) > 1


def test_a_controller_cannot_change_the_loops_states():
    x0 = hl.hover_state([0, 0, 0])
    ref = hl.fly(MODEL, hl.HierarchicalController(MODEL, hl.Hover()), x0, 0.25, control_rate=100.0,
                      delay=0.02)
    res = hl.fly(MODEL, _Failing("mutate"), x0, 0.25, control_rate=100.0, delay=0.02)
    np.testing.assert_array_equal(res.x, ref.x)


def test_an_input_of_the_wrong_size_is_refused_before_the_run():
    class Wrong(_Failing):
        def control_unchecked(self, t, x):
            return np.zeros(5)

    for kw in ({}, {"control_rate": 50.0}):
        with pytest.raises(hl.InvalidInputError, match="shape"):
            hl.fly(MODEL, Wrong("x"), hl.hover_state([0, 0, 0]), 1.0, **kw)


def test_implicit_solvers_with_the_compiled_backend():
    ctrl = hl.HierarchicalController(MODEL, hl.Hover((0.1, 0, 0)), backend="compiled")
    for method in ("Radau", "BDF"):
        res = hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), 0.5, method=method, rtol=1e-6, atol=1e-9)
        assert res.ok, res.message


def test_a_control_period_longer_than_the_run_is_one_cut_period():
    ctrl = hl.HierarchicalController(MODEL, hl.Hover((0.1, 0, 0)))
    x0 = hl.hover_state([0, 0, 0])
    a = hl.fly(MODEL, ctrl, x0, 1.0, control_rate=1e-9)
    b = hl.fly(MODEL, ctrl, x0, 1.0, control_rate=0.5)
    assert a.t.tolist() == [0.0, 1.0] and np.any(a.x_final != x0)
    # both fly one period cut at t_end: the same span 1.0, the same n_sub = ceil(span / max_substep) substeps
    # of the same held u(0) (sim.sampled.run_sampled's advance): the same operations, equal bit for bit
    np.testing.assert_array_equal(a.x_final, b.x_final)


def test_mujoco_never_passes_t_end():
    pytest.importorskip("mujoco")
    ctrl = hl.HierarchicalController(MODEL, hl.Hover())
    with pytest.raises(hl.InvalidInputError, match="multiple"):
        hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), 1.2345, control_rate=100.0, plant="mujoco")
    res = hl.fly(MODEL, ctrl, hl.hover_state([0, 0, 0]), 0.015, control_rate=100.0, plant="mujoco")
    assert res.t.tolist() == [0.0, 0.01, 0.015] and res.t_final == 0.015
