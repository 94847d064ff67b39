"""Every shipped plant, controller and reference satisfies the written contracts of
hierlin.control.protocols — by their members and by what those members do."""

import numpy as np
import pytest

import hierlin as hl
from hierlin.constraints import MonitorSpec, Orthogonal, UnitNorm, constraint_drift
from hierlin.control.protocols import Controller, Plant, Reference, satisfies
from hierlin.vehicles.quadrotor import Quadrotor, quadrotor_controller
from hierlin.vehicles.system import SystemPlant
from tolerances import FEW_OPS, LAW_ROUNDOFF, law_roundoff

REFERENCES = [hl.Saddle(7.0), hl.Hover((1, 2, 3), 0.5), hl.Circle(center=(1, 0), height=2),
              hl.FigureEight(climb=0.5), hl.Step(t0=0.5), hl.Waypoints([[0, 0, 0], [1, 2, 1], [2, 0, 0]])]


def _planar():
    return hl.ControlAffineSystem.from_fields(
        "pendulum_on_circle", ["c", "s", "w"], ["tau"],
        lambda x: ([-x[1] * x[2], x[0] * x[2], -9.81 * x[0]], [[0, 0, 1]]),
        constraints=[UnitNorm(0, 2, "angle")])


PLANTS = {"quad-load": (hl.QuadLoad(), hl.hover_state([0, 0, 0])),
          "quadrotor": (Quadrotor(), np.r_[1.0, np.zeros(12)]),
          "system": (SystemPlant(_planar()), np.array([1.0, 0.0, 0.3])),
          "rotor quad-load": (hl.RotorQuadLoad(), np.r_[hl.hover_state([0, 0, 0]), np.full(4, 0.7)])}


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_plants_satisfy_the_plant_contract(name):
    plant, x = PLANTS[name]
    assert satisfies(plant, Plant) == [] and isinstance(plant, Plant)
    n, m = plant.state_dim, plant.input_dim
    assert len(plant.state_names) == n
    x = plant.validate_state(x, "x")
    xd = plant.dynamics_unchecked(x, np.zeros(m))
    assert xd.shape == (n,) and np.all(np.isfinite(xd))
    cons = plant.constraints()
    assert all(isinstance(c, (UnitNorm, Orthogonal)) for c in cons)
    # project: a new array, back on the declared manifold, idempotent on it
    rng = np.random.default_rng(0)
    off = x + 1e-3 * rng.normal(size=n)
    before = off.copy()
    on = plant.project(off)
    np.testing.assert_array_equal(off, before)
    # a norm and a projection on entries of order 1: FEW_OPS (and projecting again moves by their rounding only)
    assert constraint_drift(cons, on)[0] < FEW_OPS
    np.testing.assert_allclose(plant.project(on), on, atol=FEW_OPS)
    if cons:  # the validator refuses what the constraints refuse
        with pytest.raises(hl.InvalidInputError):
            plant.validate_state(off, "x")
    specs = plant.monitor_specs()
    assert all(isinstance(s, MonitorSpec) for s in specs)
    one = np.asarray(plant.monitor_values(0.0, x, np.zeros(m)))
    many = np.asarray(plant.monitor_values(np.zeros(3), np.tile(x, (3, 1)), np.zeros((3, m))))
    assert one.shape == (len(specs),) and many.shape == (3, len(specs))


_MODEL, _REF = hl.QuadLoad(), hl.Hover((0.2, 0, 0.1))
#: (controller, plant) of each shipped controller, built when its test runs (not at collection:
#: every worker of the parallel suite collects this module)
CONTROLLERS = {
    "hierarchical-compiled": lambda: (hl.HierarchicalController(_MODEL, _REF, backend="compiled"), _MODEL),
    "hierarchical-python": lambda: (hl.HierarchicalController(_MODEL, _REF, backend="python"), _MODEL),
    "hover-lqr": lambda: (hl.HoverLQR(_MODEL, _REF), _MODEL),
    "geometric": lambda: (hl.GeometricController(_MODEL, _REF), _MODEL),
    "sampled-data": lambda: (hl.SampledDataController(hl.HierarchicalController(_MODEL, _REF), 100.0), _MODEL),
    "quadrotor": lambda: (quadrotor_controller(Quadrotor(), _REF), Quadrotor()),
}


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_controllers_satisfy_the_controller_contract(name):
    ctrl, plant = CONTROLLERS[name]()
    assert satisfies(ctrl, Controller) == [] and isinstance(ctrl, Controller)
    x = plant.validate_state(PLANTS["quad-load" if plant.state_dim == 19 else "quadrotor"][1])
    u = ctrl(0.0, x)
    assert u.shape == (plant.input_dim,) and np.all(np.isfinite(u))
    np.testing.assert_allclose(ctrl.control_unchecked(0.0, x), u, rtol=0, atol=law_roundoff(u))  # two calls of the law
    with pytest.raises(hl.InvalidInputError):
        ctrl(0.0, np.full(plant.state_dim, np.nan))
    if hasattr(ctrl, "monitor_specs"):
        specs = ctrl.monitor_specs()
        d = ctrl.evaluate_fast(0.0, x)
        vals = ctrl.monitor_values(0.0, x, d)
        batch = ctrl.monitor_values_batch(np.zeros(2), np.tile(x, (2, 1)))
        assert len(vals) == len(specs) and batch.shape == (2, len(specs))
        np.testing.assert_allclose(batch[0], vals, rtol=LAW_ROUNDOFF)  # the law's outputs, batched and one state
        for s, v in zip(specs, vals):  # regular at hover, with the declared sign
            assert v != 0 and (s.sign == 0 or np.sign(v) == s.sign)
    if hasattr(ctrl, "reset"):
        ctrl.reset()


@pytest.mark.parametrize("ref", REFERENCES, ids=lambda r: type(r).__name__)
def test_references_satisfy_the_reference_contract(ref):
    assert satisfies(ref, Reference) == [] and isinstance(ref, Reference)
    t = np.linspace(-1, 12, 7)
    D = ref.derivatives(t, 6)
    assert D.shape == (7, 7, len(ref.output_names)) and np.all(np.isfinite(D))
    s = ref.smoothness()
    assert s is None or s >= 6  # every shipped reference is smooth enough for the paper's law
    form = ref.c_form()
    assert form is not None, "every shipped reference has a C form"
    kind, params = form
    assert int(kind) > 0 and np.all(np.isfinite(params))


def test_a_user_reference_without_a_c_form_is_refused_by_the_compiled_loop():
    class Slow(hl.Reference):
        def derivatives(self, t, order):
            return hl.Hover((0.1, 0, 0)).derivatives(t, order)

    model = hl.QuadLoad()
    ctrl = hl.HierarchicalController(model, Slow(), backend="compiled")
    assert Slow().c_form() is None
    res = hl.simulate(model, ctrl, hl.hover_state([0, 0, 0]), 0.5)  # the SciPy loop takes it
    assert res.ok
    with pytest.raises(hl.InvalidInputError, match="no C form"):
        hl.simulate(model, ctrl, hl.hover_state([0, 0, 0]), 0.5, integrator="compiled")
