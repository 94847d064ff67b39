"""The Gymnasium environments (hierlin.envs, the extra hierlin[gym]): Gymnasium's own checker,
seeded episodes byte for byte, the held steps against the sample-and-hold loop of simulate and
the Python hold, the reward against its formula, the statuses that end episodes, the vector
environment against N single ones (autoreset included), the batched C hold against the single
one, and bad input."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import hierlin as hl  # noqa: E402
import hierlin.envs as hl_envs  # noqa: E402
from hierlin.codegen.build import compiler_available  # noqa: E402
from hierlin.envs import (COST_MAX, ENV_ID, OBSERVATION_NAMES, QuadLoadEnv, QuadLoadVectorEnv,  # noqa: E402
                          RewardWeights)
from hierlin.errors import InvalidInputError, SingularStateError  # noqa: E402
from hierlin.quadload.state import rot_to_quat  # noqa: E402
from hierlin.status import Status  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from tolerances import FEW_OPS, loop_roundoff, roundoff  # noqa: E402

needs_cc = pytest.mark.skipif(not compiler_available(), reason="the compiled holds need a C compiler")

HOVER = np.array([(0.2 + 0.1) * 9.81, 0.0, 0.0, 0.0])


def _actions(n_steps, n_envs, seed=0):
    rng = np.random.default_rng(seed)
    return HOVER + rng.normal(size=(n_steps, n_envs, 4)) * [0.5, 0.005, 0.005, 0.005]


def _episode(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs.tobytes()]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append(obs.tobytes() + np.float64(r).tobytes() + bytes([term, trunc]))
        if term or trunc:
            break
    return b"".join(out)


@pytest.mark.parametrize("mode", ["fM", "residual"])
def test_env_checker_passes(mode):
    env = QuadLoadEnv(mode=mode, t_end=0.5)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (len(OBSERVATION_NAMES),) == (31,)
    assert env.observation_space.dtype == np.float64 and env.action_space.dtype == np.float64
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float64 and env.observation_space.contains(obs)


def test_registered_id_makes_both_environments():
    env = gym.make(ENV_ID, t_end=0.2)
    assert isinstance(env.unwrapped, QuadLoadEnv)
    obs, _ = env.reset(seed=1)
    obs2, *_ = env.step(HOVER)
    assert obs2.shape == (31,)
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", t_end=0.2)
    assert isinstance(venv, QuadLoadVectorEnv) and venv.num_envs == 3
    obs, _ = venv.reset(seed=1)
    assert obs.shape == (3, 31)


def test_same_seed_same_episode_bytes_other_seed_other_start():
    A = _actions(60, 1)[:, 0]
    a = _episode(QuadLoadEnv(t_end=0.5), 7, A)
    b = _episode(QuadLoadEnv(t_end=0.5), 7, A)
    assert a == b
    env = QuadLoadEnv(t_end=0.5)
    s7, _ = env.reset(seed=7)
    s8, _ = env.reset(seed=8)
    assert not np.array_equal(s7, s8)
    # the start lies near the reference's state, on the manifold
    x0 = s7[:19]
    ref0 = hl.Saddle(7.0).derivatives(0.0, 1)
    assert np.all(np.abs(x0[7:10] - ref0[0, :3]) <= 0.1) and np.all(np.abs(x0[10:13] - ref0[1, :3]) <= 0.1)
    # normalize_state: a division by the norm, omega's projection: a few operations of order 1 (FEW_OPS), of
    # omega's size for (p, omega)
    assert abs(np.linalg.norm(x0[0:4]) - 1) < FEW_OPS and abs(np.linalg.norm(x0[13:16]) - 1) < FEW_OPS
    assert abs(x0[13:16] @ x0[16:19]) < FEW_OPS * max(1.0, np.abs(x0[16:19]).max())


def test_observation_layout_and_reward_formula():
    w = RewardWeights(position=2.0, velocity=0.5, effort=0.3, tension=4.0, termination=10.0, tension_floor=0.8)
    env = QuadLoadEnv(reward=w, t_end=0.5)
    obs0, _ = env.reset(seed=3)
    a = np.array([2.0, 0.01, -0.02, 0.2])  # M3 beyond its bound 0.05: clipped
    obs, r, term, trunc, info = env.step(a)
    assert not term and not trunc and info["status"] is None and info["t"] == pytest.approx(0.01)
    u = info["u"]
    assert u.tolist() == [2.0, 0.01, -0.02, 0.05]
    x = env.state
    assert np.array_equal(obs[:19], x)
    jet = hl.Saddle(7.0).derivatives(0.01, 1)
    # the environment's jet is the same formulas over its whole time grid (NumPy's SIMD sin, cos) and this
    # one at one time (scalar): a few operations each, of the jet's size (FEW_OPS)
    jet_tol = FEW_OPS * max(1.0, np.abs(jet[:2, :3]).max())
    assert np.allclose(obs[19:22], jet[0, :3], rtol=0, atol=jet_tol)
    assert np.allclose(obs[22:25], jet[1, :3], rtol=0, atol=jet_tol)
    assert np.array_equal(obs[25:28], x[7:10] - obs[19:22]) and np.array_equal(obs[28:31], x[10:13] - obs[22:25])
    T = float(env.plant.tension(x, u))
    # the batched tension (the environment's) and the one-state formula: ~50 operations, condition 10
    # (m_B l |p'|^2 - f (p, R e3) cancels), of the terms' size
    tension_tol = roundoff(50, condition=10, scale=max(1.0, abs(T)))
    assert info["tension"] == pytest.approx(T, abs=tension_tol)
    scale = np.array([3 * HOVER[0], 0.1, 0.1, 0.05])
    expected = -(2.0 * np.sum(obs[25:28] ** 2) + 0.5 * np.sum(obs[28:31] ** 2)
                 + 0.3 * np.sum(((u - HOVER) / scale) ** 2) + 4.0 * (max(0.0, 0.8 - T) / 0.8) ** 2)
    # the formula's ~30 operations (FEW_OPS of the reward), and the tension's rounding through the tension
    # term's slope 2 * 4.0 / 0.8 (the shortfall <= 1)
    assert r == pytest.approx(expected, abs=FEW_OPS * max(1.0, abs(expected)) + 2 * 4.0 / 0.8 * tension_tol)
    assert T < 0.8  # the tension term took part


@needs_cc
def test_residual_zero_is_the_sample_and_hold_loop_of_simulate():
    """A zero residual flies the controller's input: the compiled sample-and-hold run of
    simulate at the same rate, state for state, bit for bit."""
    env = QuadLoadEnv(mode="residual", t_end=2.0)
    env.reset(seed=5)
    x0 = env.state
    xs, us = [x0], []
    for _ in range(200):
        _, _, term, trunc, info = env.step(np.zeros(4))
        xs.append(env.state)
        us.append(info["u"])
    assert trunc and not term and info["status"] is Status.COMPLETED
    res = hl.fly(env.plant, env.controller, x0, 2.0, control_rate=100.0)
    assert res.status is Status.COMPLETED
    assert np.array_equal(res.x, np.array(xs)) and np.array_equal(res.u[:-1], np.array(us))


@needs_cc
def test_python_hold_gives_the_c_hold_numbers():
    A = _actions(30, 1, seed=2)[:, 0]
    c_env, py_env = QuadLoadEnv(t_end=0.3), QuadLoadEnv(t_end=0.3, python_hold=True)
    assert c_env._core.hold_kind == "C" and py_env._core.hold_kind == "Python"
    c_env.reset(seed=4)
    py_env.reset(seed=4)
    # the two holds perform the same RK4 substeps (4 right-hand sides each) of the plant with the same
    # (clipped) actions, in C and in NumPy: rounding only, tolerances.loop_roundoff of the substeps so far,
    # with no law (n_law = 0; LAW_CONDITION covers the open-loop plant's growth over 0.3 s: an attitude's
    # rounding reaches the position as g t^2 / 2 = 0.44 of it). The reward, -(sum of weighted squares
    # of the errors and of the tension's shortfall), moves by 2 w |e| per unit of an error (3 + 3
    # entries, weights 1 and 0.1) and by 2 w_T / T_floor per unit of the tension, whose slope in the
    # state is below 10 (m_L (2 m_B l |p'| + 2 f) / m); FEW_OPS of the reward its own rounding.
    W, t_floor = RewardWeights(), 0.5 * c_env.plant.params.m_L * c_env.plant.params.g
    n_rhs = 0
    for k, a in enumerate(A):
        oc, rc, *_ = c_env.step(a)
        op, rp, *_ = py_env.step(a)
        n_rhs += 4 * int(c_env._core.n_sub[k])
        bound = loop_roundoff(0, n_rhs, scale=max(1.0, np.abs(oc).max()))
        np.testing.assert_allclose(op, oc, rtol=0, atol=bound)
        reward_tol = (FEW_OPS * max(1.0, abs(rc)) + 6 * (W.position + W.velocity) * np.abs(oc[25:31]).max() * bound
                      + 2 * W.tension / t_floor * 10 * bound)
        assert rp == pytest.approx(rc, abs=reward_tol)


def test_truncation_at_t_end_cuts_the_last_period():
    env = QuadLoadEnv(t_end=0.055)
    env.reset(seed=0)
    for k in range(6):
        obs, r, term, trunc, info = env.step(HOVER)
        assert trunc == (k == 5) and not term
    assert info["t"] == 0.055 and info["status"] is Status.COMPLETED
    with pytest.raises(InvalidInputError, match="call reset"):
        env.step(HOVER)


def test_slack_cable_terminates_at_the_start_and_later():
    x = hl.hover_state([3.0, 0.0, 4.0])
    env = QuadLoadEnv(reward=RewardWeights(termination=50.0))
    obs0, _ = env.reset(options={"state": x})
    # no thrust at rest: zero tension, the start is refused (as every loop refuses it)
    obs, r, term, trunc, info = env.step(np.zeros(4))
    assert term and not trunc and info["status"] is Status.SLACK_CABLE and "tension" in info["message"]
    assert np.array_equal(obs, obs0) and info["t"] == 0.0 and r < -50.0
    env.reset(options={"state": x})
    for k in range(5):
        obs, r, term, trunc, info = env.step(HOVER if k < 3 else np.zeros(4))
        if term:
            break
    assert k == 3 and info["status"] is Status.SLACK_CABLE and info["t"] == pytest.approx(0.04)
    assert r <= -50.0 and np.isfinite(r)


def test_singular_states_terminate_in_residual_mode():
    env = QuadLoadEnv(mode="residual")
    x = hl.hover_state([3.0, 0.0, 4.0])
    x[0:4] = rot_to_quat(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))  # thrust horizontal: R(3,3) = 0
    env.reset(options={"state": x})
    _, r, term, _, info = env.step(np.zeros(4))
    assert term and info["status"] is Status.SINGULAR_DECOUPLING and "R(3,3)" in info["message"]
    # a residual rolling the drone drives the law into a singular condition mid-flight
    env = QuadLoadEnv(mode="residual", residual_scale=(0.5, 0.1, 0.1, 0.05))
    env.reset(seed=1)
    for k in range(700):
        _, r, term, trunc, info = env.step([0.0, 1.0, 0.0, 0.0])
        if term or trunc:
            break
    assert term and info["status"] is Status.SINGULAR_BETA1 and "beta1" in info["message"]
    assert 0.5 < info["t"] < 3.0 and r < -100.0


class _Refuses:
    """A law that refuses every state from t = 0.05 s on (a singular-state refusal)."""

    def __init__(self, reference):
        self.reference = reference

    def control_unchecked(self, t, x):
        if t >= 0.05:
            raise SingularStateError("refused for the test", which="det_beta2")
        return HOVER.copy()


def test_a_controller_refusal_is_its_status():
    env = QuadLoadEnv(mode="residual", controller=_Refuses(hl.Saddle(7.0)))
    env.reset(seed=0)
    for k in range(10):
        _, r, term, _, info = env.step(np.zeros(4))
        if term:
            break
    assert k == 5 and info["status"] is Status.SINGULAR_DECOUPLING and "refused for the test" in info["message"]


def _lockstep(venv, singles, A, seed):
    """Step a vector and N single environments (reset where the vector autoresets) side by
    side; returns the number of autoresets seen."""
    O, _ = venv.reset(seed=seed)
    for i, e in enumerate(singles):
        o, _ = e.reset(seed=seed + i)
        assert np.array_equal(o, O[i])
    again = [False] * len(singles)
    resets = 0
    for a in A:
        O, R, TE, TR, infos = venv.step(a)
        for i, e in enumerate(singles):
            if again[i]:
                o, _ = e.reset()
                r, te, tr, st = 0.0, False, False, None
                again[i] = False
                resets += 1
                assert infos["reset"][i]
            else:
                o, r, te, tr, info = e.step(a[i])
                st = info["status"]
                again[i] = te or tr
                assert np.array_equal(info["u"], infos["u"][i]) and info["t"] == infos["t"][i]
            assert np.array_equal(o, O[i]) and r == R[i] and te == TE[i] and tr == TR[i]
            assert (infos["status"][i] is st) and infos["_status"][i] == (te or tr)
    return resets


@needs_cc
def test_vector_env_equals_single_envs_with_autoreset():
    n = 5
    venv = QuadLoadVectorEnv(n, t_end=0.6)
    assert venv.hold_kind == "C (batched)"
    singles = [QuadLoadEnv(t_end=0.6) for _ in range(n)]
    A = _actions(150, n, seed=9)
    # environment 2 rolls the drone over with the thrust off, then thrusts: the cable goes slack
    A[:30, 2] = [0.0, 0.1, 0.0, 0.0]
    A[30:40, 2] = [8.0, 0.0, 0.0, 0.0]
    statuses = []
    orig = venv.step

    def step(a):
        out = orig(a)
        statuses.extend(s for s, m in zip(out[4]["status"], out[4]["_status"]) if m)
        return out

    venv.step = step
    resets = _lockstep(venv, singles, A, seed=100)
    assert Status.SLACK_CABLE in statuses and Status.COMPLETED in statuses
    assert resets >= 2 * n


@needs_cc
def test_vector_env_residual_mode_equals_single_envs():
    n = 3
    ctrl = hl.GeometricController(hl.QuadLoad(), hl.Saddle(7.0))
    venv = QuadLoadVectorEnv(n, mode="residual", controller=ctrl, t_end=0.1)
    singles = [QuadLoadEnv(mode="residual", controller=ctrl, t_end=0.1) for _ in range(n)]
    A = np.random.default_rng(1).uniform(-1, 1, size=(25, n, 4))
    assert _lockstep(venv, singles, A, seed=3) >= n


@needs_cc
def test_vector_env_threads_give_the_same_numbers():
    A = _actions(20, 64, seed=4)
    runs = []
    for threads in (1, 2):
        venv = QuadLoadVectorEnv(64, t_end=0.5, nthreads=threads)
        venv.reset(seed=0)
        runs.append([venv.step(a)[0] for a in A])
    assert all(np.array_equal(a, b) for a, b in zip(*runs))


@needs_cc
def test_batched_hold_is_the_single_hold_bit_for_bit():
    from hierlin.codegen.hold_batch_kernel import hold_batch_module
    from hierlin.quadload.flatness import reference_state
    from hierlin.sim.plant_hold import compiled_hold, plant_context

    plant = hl.QuadLoad(hl.QuadLoadParams(m_L=0.13))
    fc, _ = plant_context(plant.params, None, 10.0)
    single = compiled_hold(plant, None, 10.0)
    rng = np.random.default_rng(11)
    n = 40
    X = np.tile(reference_state(hl.Saddle(7.0)), (n, 1))
    X[:, 4:13] += rng.normal(size=(n, 9)) * 0.2
    X = hl.quadload.state.normalize_state(X)
    U = HOVER + rng.normal(size=(n, 4)) * [0.5, 0.01, 0.01, 0.01]
    T0, span, nsub = rng.uniform(0, 5, n), rng.uniform(1e-3, 2e-2, n), rng.integers(1, 12, n).astype(float)
    out, codes = np.empty_like(X), np.empty(n)
    X_in = X.copy()
    hold_batch_module().hold_batch(X, U, T0, span, nsub, fc, None, out, codes, 2)
    assert np.array_equal(X, X_in) and np.all(codes == 0)
    ref = np.array([single(X[i], U[i], T0[i], span[i], int(nsub[i]))[0] for i in range(n)])
    assert np.array_equal(out, ref)
    nsub[3] = 0.5
    with pytest.raises(ValueError, match=r"NSUB\[3\]"):
        hold_batch_module().hold_batch(X, U, T0, span, nsub, fc, None, out, codes, 1)


def test_vector_reset_seeds_each_environment():
    venv = QuadLoadVectorEnv(3, t_end=0.2)
    O, info = venv.reset(seed=[5, 6, 7])
    O2, _ = venv.reset(seed=5)
    assert np.array_equal(O, O2) and info["t"].tolist() == [0.0, 0.0, 0.0]
    x = hl.hover_state([3.0, 0.0, 4.0])
    O3, _ = venv.reset(options={"state": x})
    assert np.all(O3[:, :19] == x)


@pytest.mark.parametrize("kwargs, match", [
    (dict(mode="rotors", rotors=(1, 2)), "rotors must be \\(RotorLayout, RotorLimits\\)"),
    (dict(rotors=(hl.RotorLayout(), hl.RotorLimits())), "rotors applies to mode = 'rotors'"),
    (dict(mode="thrust"), "mode must be one of"),
    (dict(control_rate=0.0), "control_rate"),
    (dict(t_end=-1.0), "t_end"),
    (dict(M_max=(0.1, -0.1, 0.05)), "M_max"),
    (dict(controller="hierarchical"), "mode = 'residual' only"),
    (dict(mode="residual", controller="no-such-law"), "controller kind"),
    (dict(mode="residual", residual_scale=(1, 1, 1)), "residual_scale"),
    (dict(reward=RewardWeights), "RewardWeights"),
    (dict(render_mode="human"), "render_mode"),
])
def test_bad_options_are_refused_by_name(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        QuadLoadEnv(**kwargs)


def test_bad_actions_and_calls_are_refused():
    env = QuadLoadEnv(t_end=0.2)
    with pytest.raises(InvalidInputError, match="reset"):
        env.step(HOVER)
    env.reset(seed=0)
    with pytest.raises(InvalidInputError, match="finite"):
        env.step([np.nan, 0, 0, 0])
    with pytest.raises(InvalidInputError, match="shape"):
        env.step([1.0, 0.0])
    with pytest.raises(InvalidInputError, match="options takes 'state' only"):
        env.reset(options={"x0": 1})
    with pytest.raises(InvalidInputError, match="options\\['state'\\]"):
        env.reset(options={"state": np.ones(19)})
    with pytest.raises(InvalidInputError, match="RewardWeights|>= 0"):
        RewardWeights(position=-1.0)
    venv = QuadLoadVectorEnv(2, t_end=0.2)
    with pytest.raises(InvalidInputError, match="reset"):
        venv.step(np.tile(HOVER, (2, 1)))
    venv.reset(seed=0)
    with pytest.raises(InvalidInputError, match=r"shape \(2, 4\)"):
        venv.step(HOVER)
    with pytest.raises(InvalidInputError, match="num_envs"):
        QuadLoadVectorEnv(0)
    with pytest.raises(InvalidInputError, match="static law"):
        QuadLoadVectorEnv(2, mode="residual", controller="robust")


def test_cost_is_capped_for_a_diverging_state():
    assert COST_MAX == 1e12
    env = QuadLoadEnv(t_end=0.2)
    x = hl.hover_state([3.0e7, 0.0, 4.0])  # an absurd start: the position error's square is 9e14
    env.reset(options={"state": x})
    _, r, *_ = env.step(HOVER)
    assert r == -COST_MAX


@pytest.mark.parametrize("obj", [QuadLoadEnv, QuadLoadVectorEnv, RewardWeights, hl_envs.InitialSpread,
                                 QuadLoadEnv.reset, QuadLoadEnv.step, QuadLoadVectorEnv.reset,
                                 QuadLoadVectorEnv.step], ids=lambda o: o.__qualname__)
def test_public_api_documents_its_parameters(obj):
    from test_docstrings import _documented, _params

    names, _ = _documented(obj)
    missing = [p for p in _params(obj) if p not in names]
    assert not missing, f"{obj.__qualname__}: parameters without a numpydoc entry: {missing}"


def test_rotor_actions_are_the_allocated_wrench():
    """mode="rotors": four thrusts clipped to the rotor limits and mapped by the allocation; an
    episode in rotor thrusts is the "fM" episode of their wrench, byte for byte."""
    from gymnasium.utils.env_checker import check_env
    from hierlin.vehicles.rotors import RotorLimits, wrench
    env = QuadLoadEnv(mode="rotors")
    check_env(env, skip_render_check=True)
    lim = env._core.rotors[1]
    assert lim == RotorLimits.from_hover(ratio=2.0)
    assert np.all(env.action_space.low == lim.t_min) and np.all(env.action_space.high == lim.t_max)
    fm = QuadLoadEnv(mode="fM")
    rng = np.random.default_rng(5)
    hover = env._core.u_hover[0] / 4
    o1, _ = env.reset(seed=3)
    o2, _ = fm.reset(seed=3)
    for k in range(60):
        a = hover + rng.normal(scale=0.01, size=4)
        a[0] = 5.0 if k == 10 else a[0]                      # beyond t_max: clipped
        r1 = env.step(a)
        r2 = fm.step(wrench(np.clip(a, lim.t_min, lim.t_max), env._core.rotors[0]))
        assert r1[0].tobytes() == r2[0].tobytes() and r1[1] == r2[1]
        np.testing.assert_array_equal(r1[4]["u"], r2[4]["u"])


def test_a_refused_vector_seed_leaves_the_generators_alone():
    venv = QuadLoadVectorEnv(3)
    venv.reset(seed=[1, 2, 3])
    before = [r.bit_generator.state for r in venv._core.rngs]
    with pytest.raises(hl.InvalidInputError, match="nonnegative int"):
        venv.reset(seed=[9, -1, 3])
    assert [r.bit_generator.state for r in venv._core.rngs] == before
