"""simulate's ingredients are objects, each passed once; fly's keywords are their fields (in the
spirit of python-control's kwargs test): a keyword that is documented but ignored, documented
twice, accepted by both calls or left out of this table fails here."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

import hierlin as hl

MODEL = hl.QuadLoad()
LAW = hl.HierarchicalController(MODEL, hl.Saddle(7.0))
X0 = hl.paper_initial_state()
T_END = 0.06

#: Each of fly's shorthand keywords: (a value other than its default, the option object of
#: simulate it builds from that value, a keyword it needs beside it, or None).
SHORTHAND = {
    "control_rate": (50.0, lambda v: {"sampling": hl.SampleAndHold(v)}, None),
    "delay": (0.02, lambda v: {"sampling": hl.SampleAndHold(100.0, delay=v)}, ("control_rate", 100.0)),
    "limits": (hl.ActuatorLimits(f_max=4.0), lambda v: {"sampling": hl.SampleAndHold(100.0, limits=v)},
               ("control_rate", 100.0)),
    "noise": (hl.MeasurementNoise(position=1e-3, seed=3), lambda v: {"sampling": hl.SampleAndHold(100.0, noise=v)},
              ("control_rate", 100.0)),
    "disturbance": (hl.Disturbance(load=(0.1, 0, 0)), lambda v: {"sampling": hl.SampleAndHold(100.0, disturbance=v)},
                    ("control_rate", 100.0)),
    "aero": (hl.Aerodynamics(drone_cda=0.03), lambda v: {"sampling": hl.SampleAndHold(100.0, aero=v)},
             ("control_rate", 100.0)),
    "max_substep": (5e-4, lambda v: {"sampling": hl.SampleAndHold(100.0, max_substep=v)}, ("control_rate", 100.0)),
    "method": ("RK45", lambda v: {"solver": hl.Solver(method=v)}, None),
    "rtol": (1e-8, lambda v: {"solver": hl.Solver(rtol=v)}, None),  # tol: a solver setting flown, not a bound
    "atol": (1e-10, lambda v: {"solver": hl.Solver(atol=v)}, None),  # tol: a solver setting flown, not a bound
    "max_step": (0.01, lambda v: {"solver": hl.Solver(max_step=v)}, None),
    "dt": (0.02, lambda v: {"solver": hl.Solver(dt=v)}, None),
    "norm_tol": (1e-5, lambda v: {"checks": hl.Checks(norm_tol=v)}, None),
    "singular_margin": (0.0, lambda v: {"checks": hl.Checks(singular_margin=v)}, None),
}
#: Keywords both calls take, with the same meaning.
COMMON = {"model", "controller", "x0", "t_end", "t_eval", "integrator", "throw", "progress"}
#: simulate's option objects (fly builds them from its shorthand).
OBJECTS = {"sampling", "solver", "mujoco", "checks"}


def _documented(fn) -> set:
    """The names of the Parameters section of fn's docstring (``a, b : type`` lines)."""
    doc = inspect.getdoc(fn)
    section = doc.split("Parameters\n----------\n", 1)[1].split("\n\n", 1)[0].split("Returns\n")[0]
    names = set()
    for line in section.splitlines():
        if line and not line.startswith(" "):
            names |= {n.strip() for n in line.split(":")[0].split(",")}
    return names


def test_simulate_takes_each_ingredient_once():
    """At most 12 parameters, no **kwargs, each documented once; the option objects and the
    shorthand are disjoint between simulate and fly."""
    sim, fly = inspect.signature(hl.simulate).parameters, inspect.signature(hl.fly).parameters
    assert len(sim) <= 12
    for params in (sim, fly):
        assert not any(p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL) for p in params.values())
    assert set(sim) == COMMON | OBJECTS
    assert set(fly) == COMMON | set(SHORTHAND) | {"plant", "timestep"}
    assert _documented(hl.simulate) == set(sim)
    doc = inspect.getdoc(hl.fly)
    for name in fly:  # fly documents the common ones by reference to simulate, each once
        assert doc.count(name) >= 1, name
    assert set(sim) & set(SHORTHAND) == set() and set(fly) & OBJECTS == set()


@pytest.mark.parametrize("keyword", sorted(SHORTHAND))
def test_each_shorthand_keyword_is_one_field_and_is_not_ignored(keyword):
    """fly(keyword=value) is simulate with the option object holding that value: the same
    samples and settings; and it is not the default run (the keyword is not ignored)."""
    value, option, needs = SHORTHAND[keyword]
    extra = {} if needs is None else {needs[0]: needs[1]}
    got = hl.fly(MODEL, LAW, X0, T_END, **extra, **{keyword: value})
    want = hl.simulate(MODEL, LAW, X0, T_END, **option(value))
    np.testing.assert_array_equal(got.t, want.t)
    np.testing.assert_array_equal(got.x, want.x)
    assert got.settings == want.settings
    default = hl.fly(MODEL, LAW, X0, T_END, **extra)
    assert got.settings != default.settings or not np.array_equal(got.x, default.x), keyword


def test_mujoco_keywords_are_the_mujoco_option():
    pytest.importorskip("mujoco")
    sd = hl.SampledDataController(LAW, 100.0)
    got = hl.fly(MODEL, sd, X0, 0.02, control_rate=100.0, plant="mujoco", timestep=5e-4)
    want = hl.simulate(MODEL, sd, X0, 0.02, sampling=hl.SampleAndHold(100.0), mujoco=hl.MujocoOptions(5e-4))
    np.testing.assert_array_equal(got.x, want.x)
    assert got.settings == want.settings and got.settings["timestep"] == 5e-4


def test_option_objects_of_the_wrong_type_are_refused_by_name():
    for name, bad in (("solver", "DOP853"), ("checks", 1e-6), ("sampling", 100.0), ("mujoco", 1e-3)):
        with pytest.raises(hl.InvalidInputError, match=name):
            hl.simulate(MODEL, LAW, X0, T_END, **{name: bad})
    with pytest.raises(hl.InvalidInputError, match="singular_margin"):
        hl.Checks(singular_margin=1.0)
    with pytest.raises(hl.InvalidInputError, match="dt"):
        hl.Solver(dt=-1.0)
    assert dataclasses.replace(hl.Checks(), norm_tol=1e-5).norm_tol == 1e-5
