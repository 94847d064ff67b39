"""Record the stateful laws' behaviour as a fixture, before the sampled-data refactor (issue 25).

For each configuration of :data:`CONFIGS` (the robust and supervised laws, with and without the
estimate, the measurement delay and actuator limits) this writes, to ``laws_fixture.npz``:

- ``<name>/flight_T, flight_X, flight_U``: a whole closed-loop flight of the sample-and-hold loop
  (``simulate(..., control_rate=RATE, delay=, limits=, noise=)``) from the paper's start;
- ``<name>/step_t, step_y, step_u``: the law stepped by itself, reset, at the instants k/RATE on
  the measurements y_k = project(X_k + noise_k) of that flight's states (seeded noise of its
  own): the step's output for a given input history, independent of any loop.

Run from the project root with the code to record: ``python tests/data/record_laws.py``; the
test (tests/test_law_fixture.py) replays both against the current code.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import hierlin as hl
from hierlin.sim.conditions import ActuatorLimits, MeasurementNoise
from hierlin.studies.factories import make_controller

RATE = 100.0
T_END = 2.0
#: name -> (controller kind, its options, the loop's delay (s), the limits or None)
LIMITS = ActuatorLimits(f_max=6.0, M_max=(0.1, 0.1, 0.05))
CONFIGS = {
    "robust": ("robust", {}, 0.0, None),
    "robust_estimate": ("robust", {"observer_bandwidth": 120.0}, 0.0, None),
    "robust_delay_limits": ("robust", {"observer_bandwidth": 120.0, "delay": 0.01, "limits": LIMITS}, 0.01, LIMITS),
    "supervised": ("supervised", {}, 0.0, None),
    "supervised_estimate_delay_limits": ("supervised", {"observer_bandwidth": 120.0, "delay": 0.01,
                                                         "limits": LIMITS}, 0.01, LIMITS),
}
NOISE = MeasurementNoise(position=2e-3, velocity=5e-3, attitude=1e-3, rate=5e-3, cable=1e-3, cable_rate=5e-3,
                            seed=7)


def build(name):
    kind, options, _, _ = CONFIGS[name]
    return make_controller(kind, hl.QuadLoad(), hl.Saddle(7.0), rate=RATE, **options)


def measurements(X, seed=11):
    """y_k = project(X_k + noise_k): seeded, a few mm, mm/s and mrad."""
    rng = np.random.default_rng(seed)
    plant = hl.QuadLoad()
    scale = np.array([1e-3] * 4 + [5e-3] * 3 + [2e-3] * 3 + [5e-3] * 3 + [1e-3] * 3 + [5e-3] * 3)
    return np.array([plant.project(x + scale * rng.standard_normal(x.size)) for x in X])


def flight(name, law=None):
    """The closed-loop flight of configuration ``name`` (with ``law``, reset first, or a new one)."""
    _, _, delay, limits = CONFIGS[name]
    law = build(name) if law is None else law
    law.reset()
    return hl.fly(hl.QuadLoad(), law, hl.paper_initial_state(), T_END, control_rate=RATE, delay=delay,
                       limits=limits, noise=NOISE)


def steps(name, X):
    law = build(name)
    law.reset()
    t = np.arange(len(X)) / RATE
    Y = measurements(X)
    U = np.array([np.array(law.control_unchecked(tk, yk), dtype=float) for tk, yk in zip(t, Y)])
    return t, Y, U


def main(out=Path(__file__).with_name("laws_fixture.npz")):
    data = {}
    for name in CONFIGS:
        res = flight(name)
        data[f"{name}/flight_status"] = np.array(res.status.name)  # a refusal is behaviour too
        data[f"{name}/flight_T"], data[f"{name}/flight_X"], data[f"{name}/flight_U"] = res.t, res.x, res.u
        t, Y, U = steps(name, res.x[:-1])  # the states at the control instants k / RATE
        data[f"{name}/step_t"], data[f"{name}/step_y"], data[f"{name}/step_u"] = t, Y, U
        print(f"{name}: {res.status.name}, {len(res.t)} samples, {len(t)} steps, max|u| {np.abs(U).max():.3g}")
    np.savez_compressed(out, **data)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
