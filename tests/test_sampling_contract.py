"""A sampled-data law written outside the package against docs/contracts.md ("Sampling"): a
hover law with its own integrator state at its own rate declares ``sampling`` and flies in the
loops without anything registered; the loop reads the rate from the law (the rate is never
passed twice), refuses a loop at another rate and a malformed declaration."""
from __future__ import annotations

import math

import numpy as np
import pytest

import hierlin as hl
from hierlin.control.protocols import Controller, Sampling, satisfies
from hierlin.errors import InvalidInputError


class IntegralHover:
    """The hover LQR (with the reference's feed-forward) plus an integral of the load's altitude
    error on the thrust, updated once a period at ``rate`` Hz: a user's stateful law."""

    def __init__(self, model, reference, rate=50.0, ki=0.5):
        self._lqr = hl.HoverLQR(model, reference, feedforward=True)
        self.reference = reference
        self.sampling = Sampling(rate=rate, stateful=True, rebuild="IntegralHover(model, reference, rate=")
        self.ki = ki
        self.reset()

    def reset(self):
        self.integral, self.instants = 0.0, []

    def control_unchecked(self, t, x):
        self.instants.append(float(t))
        z_d = float(np.asarray(self.reference.derivatives(float(t), 0)).reshape(-1)[2])
        self.integral += (z_d - float(x[9])) / self.sampling.rate
        u = np.array(self._lqr.control_unchecked(t, x), dtype=float)
        u[0] += self.ki * self.integral
        return u

    def __call__(self, t, x):
        return self.control_unchecked(t, x)


MODEL = hl.QuadLoad()
HOVER = hl.Hover()


def _start():
    x = hl.hover_state(np.zeros(3))
    x[9] -= 0.05  # 5 cm below the hover point
    return x


def test_a_declared_law_satisfies_the_contract_and_flies_at_its_own_rate():
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    assert satisfies(law, Controller) == []
    res = hl.simulate(MODEL, law, _start(), 1.0)
    assert res.status is hl.Status.COMPLETED
    assert res.settings["control_rate_hz"] == 50.0
    # the loop reset the law and called it once a period, at k / 50 s
    k = np.arange(len(law.instants))
    np.testing.assert_allclose(law.instants, k / 50.0, rtol=0, atol=1e-12)  # tol: k·T summed in double, k <= 50
    assert len(law.instants) == 50
    again = hl.fly(MODEL, law, _start(), 1.0, control_rate=50.0)
    np.testing.assert_array_equal(res.x, again.x)


def test_the_python_hold_and_the_compiled_hold_fly_it_alike():
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    a = hl.simulate(MODEL, law, _start(), 0.5, integrator="python")
    b = hl.simulate(MODEL, law, _start(), 0.5)
    assert a.status is b.status is hl.Status.COMPLETED
    # tol: the C hold performs the Python hold's RK4 operations in their order (docs/flight.md): equal up to
    # the C and NumPy rounding of ~500 operations per right-hand side over the run's substeps
    assert np.abs(a.x - b.x).max() <= 1e-9


def test_the_slack_cable_loop_flies_it():
    from hierlin.quadload.slack import SlackCableQuadLoad
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    res = hl.simulate(SlackCableQuadLoad(), law, _start(), 0.5)
    assert res.status is hl.Status.COMPLETED and res.settings["control_rate_hz"] == 50.0
    assert len(law.instants) == 25


def test_mujoco_flies_it():
    pytest.importorskip("mujoco")
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    res = hl.fly(MODEL, law, _start(), 0.5, plant="mujoco")
    assert res.status is hl.Status.COMPLETED and res.settings["control_rate_hz"] == 50.0


def test_a_loop_at_another_rate_and_a_bad_declaration_are_refused():
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    with pytest.raises(InvalidInputError, match=r"IntegralHover\(model, reference, rate=100\)"):
        hl.fly(MODEL, law, _start(), 0.5, control_rate=100.0)
    law.sampling = {"rate": 50}
    with pytest.raises(InvalidInputError, match="controller.sampling must be a hierlin.control.protocols.Sampling"):
        hl.simulate(MODEL, law, _start(), 0.5)
    for bad, match in (({"rate": 0.0}, "rate must be a positive"), ({"rate": math.inf}, "rate must be a positive"),
                       ({"rate": 50, "delay_periods": 0.5}, "delay_periods must be a nonnegative integer"),
                       ({"rate": 50, "limits": (1, 2)}, "limits must be an ActuatorLimits"),
                       ({"rate": 50, "stateful": 1}, "stateful must be True or False")):
        with pytest.raises(InvalidInputError, match=match):
            Sampling(**bad)


def test_the_sampling_docstring_example_runs():
    import doctest

    import hierlin.control.protocols as protocols
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = [t for t in finder.find(protocols.Sampling, "Sampling", globs={}) if t.examples]
    assert tests, "Sampling's docstring has an example"
    for t in tests:
        runner.run(t)
    assert runner.failures == 0 and runner.tries >= 2


def test_compiled_forms_are_read_from_declarations():
    """The compiled loops read a plant's c_form() and a law's flight_kernel(), checked: a
    subclass has none until it declares one, a declared one is flown in C, a malformed one
    is refused naming the method."""
    from hierlin.control.protocols import FlightKernel, declared_c_form, declared_flight_kernel
    from hierlin.quadload.model import PlantCForm
    from hierlin.sim.plant_hold import compiled_hold

    class Sub(hl.QuadLoad):
        pass

    class Declared(hl.QuadLoad):
        def c_form(self):
            return PlantCForm(self.params)

    assert hl.QuadLoad().c_form() == PlantCForm(hl.QuadLoad().params) and Sub().c_form() is None
    assert compiled_hold(Sub(), None, 1.0) is None and compiled_hold(Declared(), None, 1.0) is not None
    rotors = hl.RotorQuadLoad()
    assert rotors.c_form().rotors is rotors

    class BadPlant:
        def c_form(self):
            return "quadload"

    with pytest.raises(hl.InvalidInputError, match=r"plant\.c_form\(\) must return .*PlantCForm.*'quadload'"):
        declared_c_form(BadPlant())
    with pytest.raises(hl.InvalidInputError, match="params must be a QuadLoadParams"):
        PlantCForm("heavy")

    ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Hover())
    fk = declared_flight_kernel(ctrl)
    assert isinstance(fk, FlightKernel) and fk.law is ctrl and fk.substeps == 0
    sd = declared_flight_kernel(hl.SampledDataController(ctrl, 50.0))
    assert sd.law is ctrl and sd.substeps == 4 and len(sd.weights) == 5 and sd.prediction_step == 1 / 200

    class BadLaw:
        def flight_kernel(self):
            return (ctrl, 0)

    with pytest.raises(hl.InvalidInputError, match=r"controller\.flight_kernel\(\) must return"):
        declared_flight_kernel(BadLaw())
