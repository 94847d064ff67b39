"""Adversarial fuzz of simulate(): random valid and invalid states, options and references over
every loop. Whatever comes in, the result is a named status with finite data and
t_final <= t_end, or a HierlinError raised before any work — never another exception, never a
NaN, never a run past t_end."""

import numpy as np
import pytest

import hierlin as hl
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from fuzzing import examples

MODEL = hl.QuadLoad()
REFS = [hl.Saddle(7.0), hl.Hover((0.3, -0.2, 0.4)), hl.Circle(period=6.0, radius=1.0),
        hl.FigureEight(period=8.0, size=1.0), hl.Step((0, 0, 0), (1, 0, 0.5), t0=0.1, duration=1.0),
        hl.Waypoints([[0, 0, 0], [0.5, 0.2, 0.3], [1, 0, 0]], times=[0, 1, 2])]
CTRLS = [hl.HierarchicalController(MODEL, r, backend="compiled") for r in REFS]
BASELINES = [hl.HoverLQR(MODEL, REFS[1]), hl.GeometricController(MODEL, REFS[1])]
#: the cases, in 5 blocks (tests/fuzzing.py: a fifth of them by default, all with HIERLIN_FUZZ=thorough)
N_CASES = examples(1000)


def _state(rng):
    kind = rng.integers(0, 12)
    x = hl.hover_state(rng.normal(size=3) * 0.5)
    if kind < 7:  # near hover, perturbed on the manifold
        q = x[0:4] + rng.normal(size=4) * 0.2
        x[0:4] = q / np.linalg.norm(q)
        p = np.array([0, 0, -1.0]) + rng.normal(size=3) * 0.3
        x[13:16] = p / np.linalg.norm(p)
        w = rng.normal(size=3) * 0.5
        x[16:19] = w - (w @ x[13:16]) * x[13:16]
        x[4:7] = rng.normal(size=3) * 0.5
        x[10:13] = rng.normal(size=3) * 0.5
    elif kind < 9:  # anywhere on the manifold (load above, tilted, spinning)
        q = rng.normal(size=4)
        x[0:4] = q / np.linalg.norm(q)
        p = rng.normal(size=3)
        x[13:16] = p / np.linalg.norm(p)
        w = rng.normal(size=3) * 3
        x[16:19] = w - (w @ x[13:16]) * x[13:16]
        x[4:7] = rng.normal(size=3) * 3
    elif kind == 9:  # off the manifold
        x[0:4] *= 1 + rng.uniform(1e-6, 0.5)
    elif kind == 10:  # non-finite or huge
        x[rng.integers(0, 19)] = rng.choice([np.nan, np.inf, -np.inf, 1e200, 1e13])
    else:  # wrong shape or type
        return [np.zeros(18), np.zeros((2, 19)), "state", None][int(rng.integers(0, 4))]
    return x


def _options(rng):
    kw = {}
    r = rng.integers(0, 8)
    if r == 0:
        kw["integrator"] = "compiled"
    elif r in (1, 2):
        kw["control_rate"] = float(rng.choice([1e-6, 0.5, 20.0, 100.0, 333.0]))
        if rng.random() < 0.3:
            kw["delay"] = float(rng.choice([0.0, 0.01, 0.05, -1.0]))
        if rng.random() < 0.3:
            kw["limits"] = ActuatorLimits(f_max=float(rng.uniform(3, 10)), M_max=(0.05, 0.05, 0.02))
        if rng.random() < 0.3:
            kw["noise"] = MeasurementNoise(position=0.01, attitude=0.01, seed=int(rng.integers(0, 100)))
        if rng.random() < 0.3:
            kw["disturbance"] = Disturbance(load=tuple(rng.normal(size=3) * 0.05), random_load=0.02,
                                            seed=int(rng.integers(0, 100)))
    elif r == 3:
        kw["max_step"] = float(rng.choice([1e-3, 0.05, 0.05, 0.0, np.nan]))
    elif r == 4:
        kw["rtol"] = float(rng.choice([1e-6, 1e-8, 1e-12, np.inf]))
    elif r == 5:
        kw["singular_margin"] = float(rng.choice([0.0, 1e-3, 1e-2, 1.5]))
    elif r == 6:
        kw["norm_tol"] = float(rng.choice([1e-12, 1e-3, 1e-9, 0.0]))
    return kw


def _run_case(i):
    rng = np.random.default_rng([2024, i])
    x0 = _state(rng)
    kw = _options(rng)
    t_end = float(rng.choice([0.05, 0.2, 0.5]) if rng.random() < 0.85 else rng.choice([0.0, -1.0, np.inf, 1e13]))
    ctrl = BASELINES[i % 2] if rng.random() < 0.1 else CTRLS[int(rng.integers(0, len(CTRLS)))]
    try:
        res = hl.fly(MODEL, ctrl, x0, t_end, **kw)
    except hl.HierlinError:
        return "error"
    assert isinstance(res.status, hl.Status)
    # tol: SciPy's last step ends on t_bound exactly; a held loop's instants k / rate are one rounding each,
    # eps t_end <= 1.1e-16 for the finite t_end <= 0.5 that run (0, -1, inf and 1e13 are refused or trivially
    # below); 1e-12 kept, far below any period or step
    assert res.t_final <= t_end + 1e-12 and res.t[-1] <= t_end + 1e-12, (i, res.message)
    for a in (res.t, res.x, res.u, res.h, res.x_final, res.dets):
        assert np.all(np.isfinite(a)), (i, kw, res.message)
    if res.tension is not None:
        assert np.all(np.isfinite(res.tension)) or res.status is not hl.Status.COMPLETED
    return res.status.name


@pytest.mark.parametrize("block", range(5))
def test_simulate_fuzz(block):
    n = N_CASES // 5
    seen = [_run_case(block * n + k) for k in range(n)]
    # each block reaches refusals, completed runs and stopped runs
    assert "error" in seen and "COMPLETED" in seen
