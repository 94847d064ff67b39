"""Issue 13, the simulation items: each line failed (silently or with a raw traceback) before."""

import numpy as np
import pytest

import hierlin as hl
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold

MODEL = hl.QuadLoad()


@pytest.mark.parametrize("make, match", [
    (lambda: ActuatorLimits(M_max=(np.nan,) * 3), "NaN"),
    (lambda: ActuatorLimits(f_max=np.nan), "NaN"),
    (lambda: Disturbance(random_hold=0), "random_hold"),
    (lambda: Disturbance(load=(1.0, np.nan, 0.0)), "load"),
    (lambda: Disturbance(seed=-1), "seed"),
    (lambda: MeasurementNoise(seed=-1), "seed"),
    (lambda: MeasurementNoise(position=-1.0), "nonnegative"),
    (lambda: SampleAndHold(0.0), "control_rate"),
    (lambda: SampleAndHold(100.0, max_substep=np.nan), "max_substep"),
    (lambda: SampleAndHold(100.0, delay=-1.0), "delay"),
])
def test_conditions_are_checked_when_built(make, match):
    with pytest.raises(hl.InvalidInputError, match=match):
        make()


def test_huge_entries_are_refused_not_overflowed():
    """omega = 1e200 passed validate_state (the orthogonality ratio overflowed to 0) and the
    compiled backend returned the hover input."""
    x = hl.hover_state([0, 0, 0])
    x[16:19] = [0, 0, 1e200]
    with pytest.raises(hl.InvalidInputError, match="beyond"):
        hl.validate_state(x)
    for backend in ("python", "compiled"):
        c = hl.HierarchicalController(MODEL, hl.Hover(), backend=backend)
        with pytest.raises(hl.InvalidInputError):
            c(0.0, x)
        with pytest.raises(hl.InvalidInputError):
            hl.simulate(MODEL, c, x, 1.0)


@pytest.mark.parametrize("t", [10 ** 400, float("inf"), "soon"])
def test_times_that_are_no_float(t):
    c = hl.HierarchicalController(MODEL, hl.Hover())
    with pytest.raises(hl.InvalidInputError, match="t must be"):
        c(t, hl.hover_state([0, 0, 0]))


class _NanAfter1(hl.Reference):
    def derivatives(self, t, order):
        out = hl.Hover((0.1, 0, 0)).derivatives(t, order)
        return np.where(np.asarray(t, dtype=float)[..., None, None] > 1, np.nan, out)


class _Raises(hl.Reference):
    def derivatives(self, t, order):
        if np.any(np.asarray(t) > 1):
            raise RuntimeError("no data after 1 s")
        return hl.Hover((0.1, 0, 0)).derivatives(t, order)


class _Shape(hl.Reference):
    def derivatives(self, t, order):
        return np.zeros((order + 1, 3))


@pytest.mark.parametrize("ref_cls", [_NanAfter1, _Raises])
def test_a_reference_that_fails_mid_run_ends_it_with_its_partial_result(ref_cls):
    """A NaN derivative after t = 1 was reported as 'p3 = 0' at hover; an exception escaped
    simulate with nothing kept."""
    c = hl.HierarchicalController(MODEL, ref_cls())
    for kw in ({}, {"control_rate": 50.0}):
        res = hl.fly(MODEL, c, hl.hover_state([0, 0, 0]), 2.0, **kw)
        assert res.status is hl.Status.CONTROLLER_ERROR, res.message
        # tol: the ODE loop gives up below SciPy's least step 10 ulp(t), each rejection cutting the step 5 times at
        # least: its last accepted t is within 5 x 2.2e-15 of the first failing t > 1; the held loop stops at the
        # instant 51 / 50 s, one rounding of 1.02 (2.2e-16). 1e-9 and 1e-12 kept: far inside one period, 0.02 s
        assert 1.0 - 1e-9 <= res.t_final <= 1.02 + 1e-12 and len(res.t) > 50
        assert type(ref_cls()).__name__ in res.message or "RuntimeError" in res.message
        for a in (res.t, res.x, res.u, res.h, res.dets):
            assert np.all(np.isfinite(a))
    with pytest.raises(hl.InvalidInputError, match="non-finite|derivatives") if ref_cls is _NanAfter1 \
            else pytest.raises(RuntimeError):
        c(1.5, hl.hover_state([0, 0, 0]))


def test_a_reference_of_the_wrong_shape_is_named():
    c = hl.HierarchicalController(MODEL, _Shape())
    with pytest.raises(hl.InvalidInputError, match=r"_Shape.derivatives\(t, 6\) must return an array of shape \(7, 4\)"):
        c(0.0, hl.hover_state([0, 0, 0]))
    with pytest.raises(hl.InvalidInputError, match="_Shape.derivatives"):
        hl.simulate(MODEL, c, hl.hover_state([0, 0, 0]), 1.0)


@pytest.mark.parametrize("make", [lambda: hl.Saddle(1e-300), lambda: hl.Circle(period=1e-300),
                                  lambda: hl.FigureEight(period=1e-4), lambda: hl.Circle(period=np.inf)])
def test_periods_no_vehicle_follows_are_refused(make):
    """A period of 1e-300 s overflowed to NaN derivatives (w^6 = inf)."""
    with pytest.raises(hl.InvalidInputError, match="period must be positive, finite and at least 0.001 s"):
        make()
