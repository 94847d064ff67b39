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
from user_laws import IntegralHover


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


def test_simulate_batch_flies_it_each_flight_the_single_flight():
    """A law without a compiled flight flies a batch in the Python loop, one flight after the
    other, each the single flight of hl.simulate (the law reset at each start) bit for bit;
    its state after the batch is the last flight's (it declares no snapshot)."""
    law = IntegralHover(MODEL, HOVER, rate=50.0)
    X0 = np.stack([_start(), _start() + 0.02 * np.eye(19)[7], _start() - 0.03 * np.eye(19)[9]])
    heavy = hl.QuadLoadParams(m_L=0.3)
    params = [MODEL.params, heavy, MODEL.params]
    s = hl.SampleAndHold(50.0, noise=hl.MeasurementNoise(position=1e-3, seed=3))
    batch = hl.simulate_batch(law, X0, 0.6, s, params=params, noise_seeds=[1, 2, 3], trajectories=True)
    assert batch.settings["engine"] == "python" and all(batch.completed)
    for i in range(3):
        si = hl.SampleAndHold(50.0, noise=hl.MeasurementNoise(position=1e-3, seed=i + 1))
        one = hl.simulate(hl.QuadLoad(params[i]), law, X0[i], 0.6, sampling=si)
        T, X, U = batch.trajectories[i]
        np.testing.assert_array_equal(T, one.t)
        np.testing.assert_array_equal(X, one.x)
        np.testing.assert_array_equal(batch.x_final[i], one.x[-1])
        assert batch.min_tension[i] == one.tension.min() and batch.peak_thrust[i] == one.u[:, 0].max()
    assert len(law.instants) == 30  # the last flight's
    # the heavier load sags further below the hover point before the integral lifts it
    assert batch.max_error[1] > batch.max_error[0]


def test_monte_carlo_flies_it_by_its_import_path_locally_and_on_dask():
    """``controller="user_laws:IntegralHover"``: plain data every worker imports (nothing
    registered); serial, the local pool and a Dask cluster give the same rows."""
    from hierlin.studies.montecarlo import MonteCarloSpec, monte_carlo

    spec = MonteCarloSpec(controller="user_laws:IntegralHover", controller_options={"ki": 0.8}, t_end=0.6,
                          rate=50.0, settle=0.2, reference={"kind": "hover"}, noise_position=1e-3)
    serial = monte_carlo(spec, 4, seed=3, executor="serial")
    assert all(r["status"] == "completed" for r in serial) and all(r["max_error_m"] < 0.5 for r in serial)
    assert monte_carlo(spec, 4, seed=3, executor="local", workers=2) == serial
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        assert monte_carlo(spec, 4, seed=3, executor="dask", scheduler=client) == serial
    for bad, match in (("user_laws:NoSuchLaw", "no callable 'NoSuchLaw'"), ("no_such_module:f", "cannot import"),
                       ("user_laws:", "no callable")):
        with pytest.raises(InvalidInputError, match=match):
            MonteCarloSpec(controller=bad)
    with pytest.raises(InvalidInputError, match=r"\['ki'\]"):
        MonteCarloSpec(controller="user_laws:IntegralHover", controller_options={"kp": 1.0})


def test_the_gym_env_flies_it_in_residual_mode():
    """The residual mode reads the law's declaration: its rate (another is refused), its state
    (reset at every episode; a vector of environments, which shares one law, refuses it); a
    zero residual flies the sample-and-hold loop of simulate."""
    pytest.importorskip("gymnasium")
    from hierlin.envs import QuadLoadEnv, QuadLoadVectorEnv

    law = IntegralHover(MODEL, HOVER, rate=50.0)
    env = QuadLoadEnv(mode="residual", controller=law, control_rate=50.0, t_end=0.4)
    env.reset(options={"state": _start()})
    xs = [env.state]
    for _ in range(20):
        env.step(np.zeros(4))
        xs.append(env.state)
    np.testing.assert_allclose(law.instants, np.arange(20) / 50.0, rtol=0, atol=1e-12)  # tol: k·T in double
    res = hl.simulate(MODEL, law, _start(), 0.4)
    np.testing.assert_array_equal(res.x, np.array(xs))
    env.reset(options={"state": _start()})
    assert law.instants == [] and law.integral == 0.0
    with pytest.raises(InvalidInputError, match="built for 50 Hz"):
        QuadLoadEnv(mode="residual", controller=law, control_rate=100.0)
    with pytest.raises(InvalidInputError, match="declares a state"):
        QuadLoadVectorEnv(2, mode="residual", controller=law, control_rate=50.0)


def test_a_factory_by_path_is_checked_before_anything_flies(tmp_path, monkeypatch):
    """A path is refused, naming it and the fix, where its callable cannot be called as
    factory(model, reference, rate=...): a builtin, a positional-only rate, a module that exits
    on import; a factory with **options takes any option."""
    from hierlin.studies.factories import controller_kind, make_controller

    for bad, match in (("os:system", r"cannot be called as system\(model, reference\)"),
                       ("builtins:dict", "signature .* cannot be read|cannot be called")):
        with pytest.raises(InvalidInputError, match=match):
            controller_kind(bad)
    with pytest.raises(InvalidInputError, match="cannot be called with the options"):   # its rate is positional
        make_controller("user_laws:rate_only_positionally", MODEL, HOVER, rate=25.0)
    (tmp_path / "exits_on_import.py").write_text("import sys\nsys.exit(3)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(InvalidInputError, match="cannot import module 'exits_on_import' .SystemExit"):
        controller_kind("exits_on_import:f")
    kind = controller_kind("user_laws:integral_hover")
    assert kind.any_options and not kind.needs_rate
    law = make_controller("user_laws:integral_hover", MODEL, HOVER, rate=25.0, ki=0.3)
    assert law.sampling.rate == 25.0 and law.ki == 0.3
    assert make_controller("user_laws:any_keywords", MODEL, HOVER, rate=25.0).sampling.rate == 25.0  # rate by **
    assert make_controller("user_laws:with_required_gain", MODEL, HOVER, rate=25.0, ki=0.2).ki == 0.2
    with pytest.raises(InvalidInputError, match=r"cannot be called with the options \[\].*missing a required"):
        make_controller("user_laws:with_required_gain", MODEL, HOVER, rate=25.0)


def test_a_law_that_says_nothing_of_its_state_is_not_shared_by_a_vector_env():
    pytest.importorskip("gymnasium")
    from hierlin.envs import QuadLoadVectorEnv
    from user_laws import Undeclared

    with pytest.raises(InvalidInputError, match="declares nothing of its state"):
        QuadLoadVectorEnv(2, mode="residual", controller=Undeclared(MODEL, HOVER))
    law = Undeclared(MODEL, HOVER)
    law.stateful = False
    QuadLoadVectorEnv(2, mode="residual", controller=law)   # declared static: shared
    law.stateful = 1
    with pytest.raises(InvalidInputError, match="stateful must be True or False"):
        QuadLoadVectorEnv(2, mode="residual", controller=law)

    class Raising(Undeclared):
        @property
        def stateful(self):
            raise RuntimeError("no")

    with pytest.raises(InvalidInputError, match="reading Raising.stateful raised RuntimeError: no"):
        QuadLoadVectorEnv(2, mode="residual", controller=Raising(MODEL, HOVER))


def test_batch_and_monte_carlo_refuse_what_would_measure_nothing():
    from hierlin.studies.montecarlo import MonteCarloSpec

    law = IntegralHover(MODEL, HOVER, rate=50.0)
    law.reference = lambda t: 0.0
    with pytest.raises(InvalidInputError, match="not a hierlin reference"):
        hl.simulate_batch(law, _start(), 0.1, hl.SampleAndHold(50.0))
    with pytest.raises(InvalidInputError, match=r"settle must be in \[0, t_end\)"):
        MonteCarloSpec(t_end=2.0)
    with pytest.raises(InvalidInputError, match=r"built for rate = 50 Hz \(it acts once a period\).*rate=100\)$"):
        hl.simulate_batch(IntegralHover(MODEL, HOVER, rate=50.0), _start(), 0.1, hl.SampleAndHold(100.0))
